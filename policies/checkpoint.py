"""Checkpoints: a PPO learner as one self-describing safetensors blob, and the strict reader for it.

Format (version 1): a single safetensors file, as bytes, holding

    model/<parameter name>                 every tensor of `ActorCritic.state_dict()`
    optim/<parameter name>/exp_avg         Adam's first moment of that parameter    } present for every
    optim/<parameter name>/exp_avg_sq      Adam's second moment                     } parameter once the
    optim/<parameter name>/step            Adam's step count (a float32 scalar)     } learner has stepped
    rng/generator                          the learner's shuffling generator state (uint8)

and, in the safetensors header's `__metadata__` under the key "pbrl", one JSON object:

    {"format_version": 1, "env": str, "agent": str, "architecture": {...}, "ppo_config": {...},
     "seed": int, "timesteps": int, "iteration": int, "kl_coef": float, "parents": [...],
     ...any further JSON-able keys the caller passed ("role", "final_opponent_return", ...)}

Checkpoints cross the network and sit in a shared store, so the reader treats them as untrusted:
it never unpickles (safetensors holds raw tensors only; metadata is parsed as JSON), and it
rejects, with a `CheckpointError` saying what is wrong, anything that is not a safetensors blob,
metadata that is missing or malformed, and tensors whose names, shapes or dtypes differ from the
network its own metadata declares. Hashing the blob is the store's job, not this module's.

Imports torch, safetensors and this package only; no sockets, no databases, no files (bytes in,
bytes out).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import torch
from safetensors import SafetensorError
from safetensors.torch import load as _safetensors_load
from safetensors.torch import save as _safetensors_save
from torch import Tensor

from policies.models import ActorCritic, architecture_problems, state_shapes
from policies.ppo import PPOConfig, PPOLearner

FORMAT_VERSION = 1
"""Bump this when the layout of tensors or metadata changes, and keep reading the old versions."""

METADATA_KEY = "pbrl"
"""The key of our JSON document in the safetensors `__metadata__` table."""

ADAM_STATE_KEYS = ("exp_avg", "exp_avg_sq", "step")
"""Adam's per-parameter state, in the order it is written."""

GENERATOR_TENSOR = "rng/generator"

# Metadata the learner provides; a caller may repeat these keys only with the same values.
_LEARNER_KEYS = ("architecture", "ppo_config", "seed", "iteration", "kl_coef")
# Metadata the caller must provide: which game and seat the policy plays, and its experience.
_CALLER_KEYS = ("env", "agent", "timesteps")
_REQUIRED_KEYS = ("format_version", *_CALLER_KEYS, *_LEARNER_KEYS, "parents")

# safetensors itself refuses headers over 100 MB; ours are a few kB (one entry per tensor, the metadata).
MAX_HEADER_BYTES = 4 * 1024**2
"""the largest safetensors header read (its JSON is parsed into Python objects)"""
MAX_HEADER_DEPTH = 64
"""the deepest nesting of lists and objects in the header's JSON (and in the pbrl metadata); ours is 4"""
_MAX_HEADER_BYTES = MAX_HEADER_BYTES


class CheckpointError(ValueError):
    """A blob is not a valid pbrl checkpoint; the message says what is wrong."""


@dataclass
class Checkpoint:
    """A checked checkpoint: metadata plus the tensors, keyed without their `model/`/`optim/` prefixes."""

    metadata: dict[str, Any]
    """the "pbrl" JSON document (see the module docstring)"""
    model_state: dict[str, Tensor]
    """parameter name -> tensor; loads into `ActorCritic.from_architecture(metadata["architecture"])`"""
    optimizer_state: dict[str, dict[str, Tensor]] = field(default_factory=dict)
    """parameter name -> {"exp_avg", "exp_avg_sq", "step"}; empty if the learner never stepped"""
    generator_state: Tensor | None = None
    """the learner's shuffling generator, if it was saved"""

    def build_model(self) -> ActorCritic:
        """The network with these weights."""
        model = ActorCritic.from_architecture(self.metadata["architecture"])
        model.load_state_dict(self.model_state)
        return model

    def restore_learner(self, config: PPOConfig | None = None, device: str | torch.device = "cpu") -> PPOLearner:
        """A learner that continues where the saved one stopped: weights, Adam state, kl_coef, iteration.

        `config` defaults to the saved PPO config; pass another to continue with new
        hyperparameters (the learning rate, say). The network architecture, the adapted KL
        coefficient and the iteration count always come from the checkpoint.
        """
        if config is None:
            config = PPOConfig.from_dict(self.metadata["ppo_config"])
        model = self.build_model()
        learner = PPOLearner(model, config, seed=self.metadata["seed"], device=device)
        # Adam keys its state by the parameter's position in `model.parameters()`.
        names = [name for name, _ in model.named_parameters()]
        optimizer_state = {
            "state": {i: dict(self.optimizer_state[n]) for i, n in enumerate(names) if n in self.optimizer_state},
            "param_groups": learner.optimizer.state_dict()["param_groups"],
        }
        learner.load_state_dict(
            {
                "model": self.model_state,
                "optimizer": optimizer_state,
                "kl_coef": self.metadata["kl_coef"],
                "iteration": self.metadata["iteration"],
                "generator_state": self.generator_state,
            }
        )
        return learner


# --- writing -----------------------------------------------------------------------------------


def save_checkpoint(learner: PPOLearner, metadata: Mapping[str, Any]) -> bytes:
    """Serialize `learner` with the caller's `metadata` (at least env, agent, timesteps) into one blob.

    `parents` (the checkpoints this one descends from) defaults to []. Any other JSON-able key is
    kept as is. Raises ValueError if required keys are missing, a learner-owned key is given with
    a different value than the learner's, or the metadata is not JSON-able.
    """
    state = learner.state_dict()
    document = {
        "format_version": FORMAT_VERSION,
        "architecture": learner.model.architecture,
        "ppo_config": learner.config.to_dict(),
        "seed": learner.seed,
        "iteration": state["iteration"],
        "kl_coef": state["kl_coef"],
    }
    missing = [k for k in _CALLER_KEYS if k not in metadata]
    if missing:
        raise ValueError(f"checkpoint metadata is missing {missing}")
    for key, value in metadata.items():
        if key in document and value != document[key]:
            raise ValueError(f"checkpoint metadata {key!r}={value!r} contradicts the learner's {document[key]!r}")
        document.setdefault(key, value)
    document.setdefault("parents", [])
    errors = _check_metadata(document)
    if errors:
        raise ValueError("invalid checkpoint metadata: " + "; ".join(errors))
    try:
        # allow_nan=False: NaN is not JSON, and other readers of the store would choke on it.
        header = json.dumps(document, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as e:
        raise ValueError(f"checkpoint metadata is not JSON-able: {e}") from None

    tensors: dict[str, Tensor] = {f"model/{k}": v for k, v in state["model"].items()}
    names = [name for name, _ in learner.model.named_parameters()]
    for index, param_state in state["optimizer"]["state"].items():
        for key in ADAM_STATE_KEYS:
            tensors[f"optim/{names[index]}/{key}"] = param_state[key]
    tensors[GENERATOR_TENSOR] = state["generator_state"]
    tensors = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    return _safetensors_save(tensors, metadata={METADATA_KEY: header})


# --- reading -----------------------------------------------------------------------------------


def read_metadata(data: bytes) -> dict[str, Any]:
    """The "pbrl" metadata of a blob, checked, without loading its tensors."""
    return _parse_metadata(_read_header(data))


def load_checkpoint(data: bytes) -> Checkpoint:
    """Parse and check a blob written by `save_checkpoint`; raises CheckpointError if it is not valid."""
    metadata = _parse_metadata(_read_header(data))
    try:
        tensors = _safetensors_load(bytes(data))
    except (SafetensorError, ValueError, TypeError, RuntimeError) as e:
        raise CheckpointError(f"not a valid safetensors blob: {e}") from None

    # Every tensor must be one this architecture has, with its shape and dtype: compared with the
    # declared network's shapes (computed, not built: the architecture is bounded, and nothing is
    # allocated for it before its tensors match), so a blob cannot smuggle in shapes the model
    # would reject late (or silently broadcast).
    shapes = state_shapes(metadata["architecture"])
    expected = {name: (torch.Size(shape), torch.float32) for name, shape in shapes.items()}
    model_state = {k[len("model/") :]: v for k, v in tensors.items() if k.startswith("model/")}
    _check_tensors("model", model_state, expected)

    optim = {k[len("optim/") :]: v for k, v in tensors.items() if k.startswith("optim/")}
    optimizer_state: dict[str, dict[str, Tensor]] = {}
    if optim:
        # Adam's state is all or nothing: a learner that has stepped has it for every parameter.
        expected_optim = {}
        for name, (shape, dtype) in expected.items():
            expected_optim[f"{name}/exp_avg"] = (shape, dtype)
            expected_optim[f"{name}/exp_avg_sq"] = (shape, dtype)
            expected_optim[f"{name}/step"] = (torch.Size([]), torch.float32)
        _check_tensors("optim", optim, expected_optim)
        for name in expected:
            optimizer_state[name] = {key: optim[f"{name}/{key}"] for key in ADAM_STATE_KEYS}

    generator_state = tensors.get(GENERATOR_TENSOR)
    if generator_state is not None:
        reference = torch.Generator().get_state()
        if generator_state.dtype != reference.dtype or generator_state.shape != reference.shape:
            raise CheckpointError(
                f"tensor {GENERATOR_TENSOR!r} has dtype {generator_state.dtype} and shape "
                f"{tuple(generator_state.shape)}, expected {reference.dtype} {tuple(reference.shape)}"
            )

    unknown = sorted(k for k in tensors if not k.startswith(("model/", "optim/")) and k != GENERATOR_TENSOR)
    if unknown:
        raise CheckpointError(f"unexpected tensors {unknown}")
    return Checkpoint(metadata, model_state, optimizer_state, generator_state)


def _read_header(data: bytes) -> dict[str, Any]:
    """The safetensors header: an 8-byte little-endian length, then that many bytes of JSON."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CheckpointError(f"a checkpoint is bytes, got {type(data).__name__}")
    data = memoryview(data)
    if len(data) < 8:
        raise CheckpointError(f"not a safetensors blob: {len(data)} bytes is shorter than its 8-byte header length")
    header_len = int.from_bytes(data[:8], "little")
    if header_len > min(len(data) - 8, _MAX_HEADER_BYTES):
        raise CheckpointError(
            f"not a safetensors blob: declared header length {header_len} exceeds the {len(data)}-byte blob"
        )
    try:
        header = json.loads(bytes(data[8 : 8 + header_len]).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"not a safetensors blob: its header is not JSON ({e})") from None
    except RecursionError:  # json's C parser recurses once per level, whatever the depth check below
        raise CheckpointError(f"not a pbrl checkpoint: its header's JSON is nested deeper than {MAX_HEADER_DEPTH} "
                              f"levels") from None
    if _depth(header) > MAX_HEADER_DEPTH:
        raise CheckpointError(f"not a pbrl checkpoint: its header's JSON is nested deeper than {MAX_HEADER_DEPTH} "
                              f"levels")
    if not isinstance(header, dict):
        raise CheckpointError("not a safetensors blob: its header is not a JSON object")
    return header


def _depth(value: Any) -> int:
    """How deep lists and dicts nest in `value` (a scalar: 0), without recursion; stops counting
    past MAX_HEADER_DEPTH."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, (list, dict)):
            deepest = max(deepest, depth)
            if depth > MAX_HEADER_DEPTH:
                return depth
            stack.extend((child, depth + 1) for child in (item.values() if isinstance(item, dict) else item))
    return deepest


def _parse_metadata(header: Mapping[str, Any]) -> dict[str, Any]:
    table = header.get("__metadata__")
    if not isinstance(table, dict) or METADATA_KEY not in table:
        raise CheckpointError(f"no pbrl metadata: the safetensors header has no __metadata__[{METADATA_KEY!r}]")
    text = table[METADATA_KEY]
    if not isinstance(text, str):
        raise CheckpointError(f"pbrl metadata must be a JSON string, got {type(text).__name__}")
    try:
        # json, never pickle: whatever the string holds, it stays data.
        metadata = json.loads(text)
    except json.JSONDecodeError as e:
        raise CheckpointError(f"pbrl metadata is not JSON: {e}") from None
    except RecursionError:
        raise CheckpointError(f"pbrl metadata is nested deeper than {MAX_HEADER_DEPTH} levels") from None
    if _depth(metadata) > MAX_HEADER_DEPTH:
        raise CheckpointError(f"pbrl metadata is nested deeper than {MAX_HEADER_DEPTH} levels")
    if not isinstance(metadata, dict):
        raise CheckpointError(f"pbrl metadata must be a JSON object, got {type(metadata).__name__}")
    version = metadata.get("format_version")
    if version != FORMAT_VERSION or isinstance(version, bool):
        raise CheckpointError(f"unsupported checkpoint format_version {version!r}; this code reads {FORMAT_VERSION}")
    errors = _check_metadata(metadata)
    if errors:
        raise CheckpointError("invalid pbrl metadata: " + "; ".join(errors))
    return metadata


def _check_metadata(metadata: Mapping[str, Any]) -> list[str]:
    """Every problem with a metadata document, as messages (empty when it is valid)."""

    def is_int(x: Any) -> bool:
        return isinstance(x, int) and not isinstance(x, bool)

    missing = [k for k in _REQUIRED_KEYS if k not in metadata]
    if missing:
        return [f"missing keys {missing}"]
    errors = []
    for key in ("env", "agent"):
        if not isinstance(metadata[key], str) or not metadata[key]:
            errors.append(f"{key} must be a non-empty string, got {metadata[key]!r}")
    for key in ("timesteps", "iteration"):
        if not is_int(metadata[key]) or metadata[key] < 0:
            errors.append(f"{key} must be a non-negative integer, got {metadata[key]!r}")
    if not is_int(metadata["seed"]):
        errors.append(f"seed must be an integer, got {metadata['seed']!r}")
    kl_coef = metadata["kl_coef"]
    if isinstance(kl_coef, bool) or not isinstance(kl_coef, (int, float)) or not math.isfinite(kl_coef) or kl_coef < 0:
        errors.append(f"kl_coef must be a finite number >= 0, got {kl_coef!r}")
    parents = metadata["parents"]
    if not isinstance(parents, list) or not all(isinstance(p, (str, int)) and not isinstance(p, bool) for p in parents):
        errors.append(f"parents must be a list of checkpoint ids (strings or integers), got {parents!r}")
    errors += [f"bad architecture: {problem}" for problem in architecture_problems(metadata["architecture"])]
    ppo_config = metadata["ppo_config"]
    if not isinstance(ppo_config, dict):
        errors.append(f"ppo_config must be an object, got {ppo_config!r}")
    else:
        try:
            PPOConfig.from_dict(ppo_config).validate()
        except (ValueError, TypeError) as e:
            errors.append(f"bad ppo_config: {e}")
    return errors


def _check_tensors(
    prefix: str, found: Mapping[str, Tensor], expected: Mapping[str, tuple[torch.Size, torch.dtype]]
) -> None:
    missing = sorted(set(expected) - set(found))
    extra = sorted(set(found) - set(expected))
    if missing or extra:
        raise CheckpointError(
            f"{prefix} tensors do not match the declared architecture: "
            f"missing {[f'{prefix}/{k}' for k in missing]}, unexpected {[f'{prefix}/{k}' for k in extra]}"
        )
    for name, (shape, dtype) in expected.items():
        tensor = found[name]
        if tensor.shape != shape or tensor.dtype != dtype:
            raise CheckpointError(
                f"tensor {prefix}/{name} has shape {tuple(tensor.shape)} and dtype {tensor.dtype}; "
                f"the declared architecture needs {tuple(shape)} {dtype}"
            )
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            raise CheckpointError(f"tensor {prefix}/{name} holds NaN or infinite values")
