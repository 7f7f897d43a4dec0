"""The actor-critic network every pbrl policy uses, and its categorical action distributions.

`ActorCritic` follows CleanRL's `Agent` (`cleanrl/ppo.py`): two separate MLPs on the flat float32
observation, a policy head that outputs logits and a value head that outputs V(s), orthogonal
init made visible by `layer_init`, and the same method names (`get_value`,
`get_action_and_value`). Actions are one categorical (`Discrete(n)`) or a product of independent
categoricals (`MultiDiscrete(nvec)`); the joint log-probability and entropy of a product are the
sums over its factors.

The distributions are written out by hand (`log_softmax`, `gather`, `torch.multinomial`) rather
than with `torch.distributions`: it is a few lines, it skips argument validation on the rollout hot
path, and it lets every sample come from an explicit `torch.Generator`, so rollouts replay exactly.

This module imports torch, numpy and gymnasium's spaces (to read the envs' spaces); no sockets, no
databases.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping

import numpy as np
import torch
from gymnasium import spaces
from torch import Tensor, nn

from policies.settings import MAX_HIDDEN_LAYERS, MAX_HIDDEN_SIZE

# Hidden-layer nonlinearities an architecture may name. Keep the names stable: they are stored
# in checkpoint metadata.
ACTIVATIONS: dict[str, Callable[[], nn.Module]] = {
    "tanh": nn.Tanh,
    "relu": nn.ReLU,
}

_ARCHITECTURE_KEYS = ("obs_dim", "action_nvec", "hidden_sizes", "activation")

# Bounds on an architecture, checked before any module is allocated: a checkpoint's metadata
# declares one, and a blob of a few bytes must not make its reader build a network of gigabytes.
MAX_OBS_DIM = 1 << 16
"""the widest observation (a fully observed 32 x 32 Laser Tag map has 4,096 inputs)"""
MAX_ACTIONS = 1 << 16
"""the most logits in all the action factors"""
MAX_PARAMETERS = 50_000_000
"""the most parameters of the actor and the critic together (200 MB of float32)"""


def layer_init(layer: nn.Linear, std: float = np.sqrt(2), bias_const: float = 0.0) -> nn.Linear:
    """Orthogonal weights with gain `std` and a constant bias, as in CleanRL (and PPO's reference code)."""
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


def _mlp(in_dim: int, hidden_sizes: tuple[int, ...], out_dim: int, activation: str, out_std: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden_sizes:
        layers += [layer_init(nn.Linear(in_dim, width)), ACTIVATIONS[activation]()]
        in_dim = width
    layers.append(layer_init(nn.Linear(in_dim, out_dim), std=out_std))
    return nn.Sequential(*layers)


def _is_int(x: Any) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _check_architecture(obs_dim: Any, action_nvec: Any, hidden_sizes: Any, activation: Any) -> list[str]:
    """Every problem with an architecture, as messages (empty when it is valid), its bounds included;
    nothing is allocated."""
    errors = []
    if not _is_int(obs_dim) or not 1 <= obs_dim <= MAX_OBS_DIM:
        errors.append(f"obs_dim must be an integer from 1 to {MAX_OBS_DIM:,}, got {obs_dim!r}")
    if (
        not isinstance(action_nvec, (tuple, list))
        or not 1 <= len(action_nvec) <= MAX_ACTIONS
        or not all(_is_int(n) and n >= 1 for n in action_nvec)
        or sum(action_nvec) > MAX_ACTIONS
    ):
        errors.append(f"action_nvec must be a non-empty sequence of positive integers summing to at most "
                      f"{MAX_ACTIONS:,}, got {str(action_nvec)[:100]}")
    if (not isinstance(hidden_sizes, (tuple, list)) or len(hidden_sizes) > MAX_HIDDEN_LAYERS
            or not all(_is_int(h) and 1 <= h <= MAX_HIDDEN_SIZE for h in hidden_sizes)):
        errors.append(f"hidden_sizes must be at most {MAX_HIDDEN_LAYERS} integers from 1 to {MAX_HIDDEN_SIZE:,}, "
                      f"got {str(hidden_sizes)[:100]}")
    if activation not in ACTIVATIONS:
        errors.append(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
    if not errors:
        count = sum(math.prod(shape) for shape in _shapes(int(obs_dim), [int(n) for n in action_nvec],
                                                          [int(h) for h in hidden_sizes]).values())
        if count > MAX_PARAMETERS:
            errors.append(f"the network would have {count:,} parameters, over the limit of {MAX_PARAMETERS:,}")
    return errors


def _shapes(obs_dim: int, action_nvec: list[int], hidden_sizes: list[int]) -> dict[str, tuple[int, ...]]:
    """The state_dict shapes of `ActorCritic(obs_dim, action_nvec, hidden_sizes)`, by arithmetic:
    each net a `_mlp`, its Linear layers at the even indexes of its Sequential."""
    shapes = {}
    for net, out_dim in (("critic", 1), ("actor", sum(action_nvec))):
        widths = [obs_dim, *hidden_sizes, out_dim]
        for layer, (fan_in, fan_out) in enumerate(zip(widths, widths[1:])):
            shapes[f"{net}.{2 * layer}.weight"] = (fan_out, fan_in)
            shapes[f"{net}.{2 * layer}.bias"] = (fan_out,)
    return shapes


def architecture_problems(architecture: Any) -> list[str]:
    """Every problem with an `architecture` dict (`ActorCritic.architecture`), bounds included, as
    messages; nothing is built."""
    if not isinstance(architecture, Mapping):
        return [f"architecture must be a dict, got {type(architecture).__name__}"]
    missing = [k for k in _ARCHITECTURE_KEYS if k not in architecture]
    unknown = sorted(map(str, set(architecture) - set(_ARCHITECTURE_KEYS)))
    if missing or unknown:
        return [f"architecture has missing keys {missing} and unknown keys {unknown[:10]}"]
    return _check_architecture(*(architecture[key] for key in _ARCHITECTURE_KEYS))


def state_shapes(architecture: Mapping[str, Any]) -> dict[str, tuple[int, ...]]:
    """Parameter name -> shape of the network `architecture` declares, without building it
    (ValueError for an architecture `architecture_problems` refuses)."""
    errors = architecture_problems(architecture)
    if errors:
        raise ValueError("invalid ActorCritic architecture: " + "; ".join(errors))
    return _shapes(int(architecture["obs_dim"]), [int(n) for n in architecture["action_nvec"]],
                   [int(h) for h in architecture["hidden_sizes"]])


class ActorCritic(nn.Module):
    """Separate actor and critic MLPs over a flat observation, with (factorized) categorical actions.

    `action_nvec=(n,)` is one categorical over n actions (a `Discrete(n)` space) and actions are
    int64 of shape `(B,)`; `action_nvec=(n_1, ..., n_k)` with k > 1 is k independent categoricals
    (a `MultiDiscrete` space) and actions are int64 of shape `(B, k)`.
    """

    def __init__(
        self,
        obs_dim: int,
        action_nvec: tuple[int, ...],
        hidden_sizes: tuple[int, ...] = (256, 256),
        activation: str = "tanh",
    ):
        super().__init__()
        errors = _check_architecture(obs_dim, action_nvec, hidden_sizes, activation)
        if errors:
            raise ValueError("invalid ActorCritic architecture: " + "; ".join(errors))
        self.obs_dim = int(obs_dim)
        self.action_nvec = tuple(int(n) for n in action_nvec)
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        self.activation = activation
        # A single factor is a Discrete space: its actions carry no factor axis.
        self.is_multi_discrete = len(self.action_nvec) > 1

        # Separate networks, no shared trunk (CleanRL's choice and RLlib's `vf_share_layers=False`),
        # so the value loss cannot pull the policy's features around. The small policy-head gain
        # (0.01) starts the policy near uniform; the value head starts at unit scale.
        self.critic = _mlp(self.obs_dim, self.hidden_sizes, 1, activation, out_std=1.0)
        self.actor = _mlp(self.obs_dim, self.hidden_sizes, sum(self.action_nvec), activation, out_std=0.01)

    # --- construction --------------------------------------------------------------------------

    @classmethod
    def from_spaces(
        cls,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        hidden_sizes: tuple[int, ...] = (256, 256),
        activation: str = "tanh",
    ) -> "ActorCritic":
        """Build the network for a gymnasium 1-D `Box` observation and `Discrete`/`MultiDiscrete` action.

        A `MultiDiscrete` with a single factor is indistinguishable from `Discrete` here: its
        actions come out with shape `(B,)`, so give such a game a `Discrete` space instead.
        """
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise ValueError(f"observation space must be a 1-D gymnasium Box, got {observation_space!r}")
        if isinstance(action_space, spaces.Discrete):
            if int(action_space.start) != 0:
                raise ValueError(f"Discrete action space must start at 0, got {action_space!r}")
            action_nvec: tuple[int, ...] = (int(action_space.n),)
        elif isinstance(action_space, spaces.MultiDiscrete):
            nvec = np.asarray(action_space.nvec)
            if nvec.ndim != 1:
                raise ValueError(f"MultiDiscrete action space must be 1-D, got {action_space!r}")
            if np.any(np.asarray(getattr(action_space, "start", 0)) != 0):  # `start` is new in gymnasium 1.0
                raise ValueError(f"MultiDiscrete action space must start at 0, got {action_space!r}")
            action_nvec = tuple(int(n) for n in nvec)
        else:
            raise ValueError(f"action space must be a gymnasium Discrete or MultiDiscrete, got {action_space!r}")
        return cls(int(observation_space.shape[0]), action_nvec, tuple(hidden_sizes), activation)

    @property
    def architecture(self) -> dict[str, Any]:
        """What `from_architecture` needs to rebuild this network (JSON-able; stored in checkpoints)."""
        return {
            "obs_dim": self.obs_dim,
            "action_nvec": list(self.action_nvec),
            "hidden_sizes": list(self.hidden_sizes),
            "activation": self.activation,
        }

    @classmethod
    def from_architecture(cls, architecture: Mapping[str, Any]) -> "ActorCritic":
        """Rebuild a (freshly initialized) network from an `architecture` dict; ValueError if malformed."""
        errors = architecture_problems(architecture)
        if errors:
            raise ValueError("invalid ActorCritic architecture: " + "; ".join(errors))
        return cls(
            architecture["obs_dim"],
            architecture["action_nvec"],
            architecture["hidden_sizes"],
            architecture["activation"],
        )

    # --- the distribution ----------------------------------------------------------------------

    def _as_obs(self, obs: Tensor | np.ndarray) -> Tensor:
        # Zero-copy for float32 arrays already on the model's device (numpy from the envs included).
        return torch.as_tensor(obs, dtype=torch.float32, device=self.critic[0].weight.device)

    def _factor_log_probs(self, obs: Tensor) -> tuple[Tensor, ...]:
        """Normalized log-probabilities, one `(B, n_i)` tensor per action factor."""
        logits = self.actor(obs)
        return tuple(torch.log_softmax(l, dim=-1) for l in logits.split(self.action_nvec, dim=-1))

    def _sample(self, factor_log_probs: tuple[Tensor, ...], generator: torch.Generator | None) -> Tensor:
        # One multinomial draw per factor from the caller's generator, so rollouts replay exactly.
        samples = [torch.multinomial(lp.exp(), 1, generator=generator) for lp in factor_log_probs]
        action = torch.cat(samples, dim=-1)  # (B, k)
        return action if self.is_multi_discrete else action.squeeze(-1)

    def _log_prob(self, factor_log_probs: tuple[Tensor, ...], action: Tensor) -> Tensor:
        """log pi(a|s) of a `(B,)` or `(B, k)` action: the sum of its factors' log-probabilities."""
        action = action.long()
        columns = action.unsqueeze(-1) if not self.is_multi_discrete else action
        if columns.dim() != 2 or columns.shape[-1] != len(self.action_nvec):
            expected = f"(B, {len(self.action_nvec)})" if self.is_multi_discrete else "(B,)"
            raise ValueError(f"actions must have shape {expected}, got {tuple(action.shape)}")
        return sum(lp.gather(-1, columns[:, i : i + 1]).squeeze(-1) for i, lp in enumerate(factor_log_probs))

    @staticmethod
    def _entropy(factor_log_probs: tuple[Tensor, ...]) -> Tensor:
        """Entropy of the product distribution: the sum of the factors' entropies."""
        return sum(-(lp.exp() * lp).sum(-1) for lp in factor_log_probs)

    # --- CleanRL's interface -------------------------------------------------------------------

    def get_value(self, obs: Tensor) -> Tensor:
        """V(s), shape `(B,)`."""
        return self.critic(self._as_obs(obs)).squeeze(-1)

    def get_action_and_value(
        self,
        obs: Tensor,
        action: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(action, log pi(action|s), entropy, V(s)); samples an action from `generator` if none is given."""
        obs = self._as_obs(obs)
        factor_log_probs = self._factor_log_probs(obs)
        if action is None:
            action = self._sample(factor_log_probs, generator)
        logprob = self._log_prob(factor_log_probs, action)
        entropy = self._entropy(factor_log_probs)
        return action, logprob, entropy, self.critic(obs).squeeze(-1)

    @torch.no_grad()
    def sample(self, obs: Tensor | np.ndarray, generator: torch.Generator | None = None) -> Tensor:
        """An action for a frozen player (an opponent, a victim): the actor alone, no critic.

        Draws from `generator` exactly as `act` does, so either can play a seat reproducibly."""
        return self._sample(self._factor_log_probs(self._as_obs(obs)), generator)

    @torch.no_grad()
    def act(self, obs: Tensor | np.ndarray, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Rollout step without autograd or entropy: (action, log pi(action|s), V(s))."""
        obs = self._as_obs(obs)
        factor_log_probs = self._factor_log_probs(obs)
        action = self._sample(factor_log_probs, generator)
        return action, self._log_prob(factor_log_probs, action), self.critic(obs).squeeze(-1)


class StackedActors:
    """Frozen actors of one architecture played together: row i of a batch is played by actor
    `assignment[i]`, with one batched matmul per layer instead of one forward pass per actor.

    Worth it when many actors play few rows each (a large PBRL population, where each env copy
    keeps its sampled opponent for a whole episode): the per-row weights are gathered once per
    `assign`, and every step then costs one `baddbmm` per layer whatever the population size.
    """

    def __init__(self, models: list[ActorCritic]):
        if not models:
            raise ValueError("StackedActors needs at least one actor")
        architectures = [m.architecture for m in models]
        if any(a != architectures[0] for a in architectures):
            raise ValueError("stacked actors must share one architecture")
        self.template = models[0]
        layers = [[layer for layer in m.actor if isinstance(layer, nn.Linear)] for m in models]
        # (n, in, out) weights and (n, 1, out) biases, so that a gathered row multiplies as x @ W + b.
        self._weights = [torch.stack([ls[j].weight.detach().T for ls in layers]) for j in range(len(layers[0]))]
        self._biases = [torch.stack([ls[j].bias.detach().unsqueeze(0) for ls in layers]) for j in range(len(layers[0]))]
        self._rows: list[tuple[Tensor, Tensor]] | None = None

    def assign(self, assignment: Tensor) -> None:
        """Which actor plays each row from now on: an int64 `(B,)` of indices into the models."""
        self._rows = [(w[assignment], b[assignment]) for w, b in zip(self._weights, self._biases)]

    @torch.no_grad()
    def logits(self, obs: Tensor) -> Tensor:
        """`(B, sum(action_nvec))`: row i through the actor assigned to row i."""
        if self._rows is None:
            raise RuntimeError("call assign() before playing")
        x = self.template._as_obs(obs).unsqueeze(1)  # (B, 1, obs_dim)
        linear = iter(self._rows)
        for module in self.template.actor:
            if isinstance(module, nn.Linear):
                weight, bias = next(linear)
                x = torch.baddbmm(bias, x, weight)
            else:
                x = module(x)
        return x.squeeze(1)

    @torch.no_grad()
    def sample(self, obs: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """One action per row, each from the actor assigned to the row."""
        split = self.logits(obs).split(self.template.action_nvec, dim=-1)
        return self.template._sample(tuple(torch.log_softmax(l, dim=-1) for l in split), generator)
