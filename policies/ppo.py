"""Proximal Policy Optimization: GAE, the loss, and the learner that runs the update.

The algorithm is PPO with the clipped surrogate objective (Schulman et al. 2017,
https://arxiv.org/abs/1707.06347) plus the adaptive KL penalty that RLlib's PPO adds on top of it,
written the way CleanRL's `cleanrl/ppo.py` writes it: the paper's names, one idea per line,
section comments in the update loop. The defaults mirror RLlib's PPO defaults, the implementation
the reproduced papers trained with.

The config, `PPOConfig`, lives in `policies.settings` (no torch there, so that the coordinator can
validate a job's settings); it is imported here under its old name as well.

`compute_gae` and `ppo_loss` are pure functions of tensors; `PPOLearner` owns the optimizer, the
adaptive KL coefficient and the iteration count, and nothing else: no rollouts, no files, no
sockets, no databases (the worker wraps it in a process shell; `policies.checkpoint` serializes it).
"""

from __future__ import annotations

from typing import Any, Mapping

import torch
from torch import Tensor

from policies.models import ActorCritic
from policies.settings import PPOConfig

BATCH_KEYS = ("obs", "actions", "logprobs", "advantages", "returns", "values")
"""What a training batch holds, every entry flat over samples: `(B, ...)`."""


# --- generalized advantage estimation ----------------------------------------------------------


def compute_gae(
    rewards: Tensor,
    values: Tensor,
    next_values: Tensor,
    terminated: Tensor,
    episode_end: Tensor,
    gamma: float,
    gae_lambda: float,
) -> tuple[Tensor, Tensor]:
    """Generalized advantage estimates and value targets (Schulman et al. 2015), over `(T, N)` tensors.

    Args:
        rewards: r_t, the reward received for the action at step t.
        values: V(s_t) under the policy that acted.
        next_values: V(s_{t+1}) of the observation reached after step t. Inside an episode that is
            values[t + 1]; at a truncation (time limit) it is the value of the episode's final
            observation, so the return is bootstrapped there; after the last rollout step it is the
            value of the observation that follows it. Ignored where `terminated`.
        terminated: the episode really ended at step t (no future reward, so no bootstrap).
        episode_end: terminated or truncated at step t: the recursion does not flow across it.

    Returns:
        (advantages, returns), with returns = advantages + values, the targets of the value loss.
    """
    shape = rewards.shape
    others = {"values": values, "next_values": next_values, "terminated": terminated, "episode_end": episode_end}
    for name, x in others.items():
        if x.shape != shape:
            raise ValueError(f"{name} has shape {tuple(x.shape)}, expected {tuple(shape)} like rewards")

    # where, not a multiply by (1 - terminated): whatever next_values holds there (even NaN) is unused.
    bootstrap = torch.where(terminated.bool(), torch.zeros_like(next_values), gamma * next_values)
    deltas = rewards + bootstrap - values
    # Truncation ends the recursion but not the bootstrap: the two masks differ exactly there.
    nonend = 1.0 - episode_end.to(values.dtype)

    advantages = torch.zeros_like(values)
    lastgaelam = torch.zeros_like(values[0])
    for t in reversed(range(shape[0])):
        advantages[t] = lastgaelam = deltas[t] + gamma * gae_lambda * nonend[t] * lastgaelam
    returns = advantages + values
    return advantages, returns


# --- the loss ----------------------------------------------------------------------------------


def ppo_loss(
    model: ActorCritic,
    mb: Mapping[str, Tensor],
    clip_coef: float,
    clip_vloss: bool,
    vf_clip: float,
    vf_coef: float,
    ent_coef: float,
    kl_coef: float,
) -> tuple[Tensor, dict[str, Tensor]]:
    """The PPO loss of one minibatch and its diagnostics (detached scalars).

    `mb` holds obs, actions, logprobs (under the policy that acted), advantages (already
    normalized if wanted), returns and values (under the critic that acted).

    loss = pg_loss + vf_coef * v_loss - ent_coef * entropy + kl_coef * approx_kl
    """
    _, newlogprob, entropy, newvalue = model.get_action_and_value(mb["obs"], mb["actions"])
    logratio = newlogprob - mb["logprobs"]
    ratio = logratio.exp()

    # KL(old || new), estimated from samples of the old policy with joschu's k3 estimator,
    # ((r - 1) - log r): unbiased and always >= 0 (http://joschu.net/blog/kl-approx.html).
    # RLlib penalizes the exact KL between the old and new action distributions; the batch
    # carries only the old log-probabilities of the taken actions, so the estimator stands in.
    approx_kl = ((ratio - 1) - logratio).mean()
    clipfrac = ((ratio - 1.0).abs() > clip_coef).float().mean()

    # Policy loss: the clipped surrogate objective, negated for gradient descent
    mb_advantages = mb["advantages"]
    pg_loss1 = -mb_advantages * ratio
    pg_loss2 = -mb_advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)
    pg_loss = torch.max(pg_loss1, pg_loss2).mean()

    # Value loss: optionally pessimistic over the prediction clipped around the old value (PPO2)
    v_loss_unclipped = (newvalue - mb["returns"]) ** 2
    if clip_vloss:
        v_clipped = mb["values"] + torch.clamp(newvalue - mb["values"], -vf_clip, vf_clip)
        v_loss_clipped = (v_clipped - mb["returns"]) ** 2
        v_loss = 0.5 * torch.max(v_loss_unclipped, v_loss_clipped).mean()
    else:
        v_loss = 0.5 * v_loss_unclipped.mean()

    entropy_loss = entropy.mean()
    loss = pg_loss + vf_coef * v_loss - ent_coef * entropy_loss + kl_coef * approx_kl

    stats = {
        "loss": loss.detach(),
        "pg_loss": pg_loss.detach(),
        "v_loss": v_loss.detach(),
        "entropy": entropy_loss.detach(),
        "approx_kl": approx_kl.detach(),
        "clipfrac": clipfrac,
    }
    return loss, stats


def adapt_kl_coef(kl_coef: float, kl: float, kl_target: float) -> float:
    """RLlib's adaptive KL rule: raise the penalty when the update moved too far, lower it when too little."""
    if kl > 2.0 * kl_target:
        return kl_coef * 1.5
    if kl < 0.5 * kl_target:
        return kl_coef * 0.5
    return kl_coef


def explained_variance(y_pred: Tensor, y_true: Tensor) -> float:
    """1 - Var[y_true - y_pred] / Var[y_true]: 1 for a perfect critic, <= 0 for one no better than a constant.

    NaN when Var[y_true] = 0, where it is undefined (as in CleanRL).
    """
    var_y = y_true.var()
    return float("nan") if var_y == 0 else float(1 - (y_true - y_pred).var() / var_y)


# --- the learner -------------------------------------------------------------------------------


class PPOLearner:
    """Runs PPO updates on one policy: owns its Adam optimizer, adaptive KL coefficient and iteration count.

    `seed` seeds the learner's own generator, which shuffles minibatches when `update` is not
    given one; its state travels with `state_dict`, so a restored learner shuffles the same way.
    """

    def __init__(self, model: ActorCritic, config: PPOConfig, seed: int, device: str | torch.device = "cpu"):
        config.validate()
        self.config = config
        self.seed = int(seed)
        self.device = torch.device(device)
        self.model = model.to(self.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.learning_rate, eps=config.adam_eps)
        self.kl_coef = float(config.kl_coef)
        self.iteration = 0  # completed calls to `update`
        # Minibatch shuffling stays on the CPU so that the same seed shuffles alike on any device.
        self.generator = torch.Generator(device="cpu").manual_seed(self.seed)

    def update(self, batch: Mapping[str, Tensor], generator: torch.Generator | None = None) -> dict[str, float]:
        """One PPO update: `num_epochs` passes of shuffled minibatches over a flat batch.

        `batch` holds `BATCH_KEYS`, each with the same leading length B (normally
        `config.batch_size`). `generator` (a CPU generator) shuffles the minibatches; without it the
        learner's own is used. Returns the diagnostics averaged over every minibatch, the
        explained variance of the old values, and the KL coefficient and learning rate that were
        in effect; then adapts the KL coefficient. Raises FloatingPointError on a non-finite loss,
        before any step is taken with it.
        """
        cfg = self.config
        generator = self.generator if generator is None else generator
        missing = [k for k in BATCH_KEYS if k not in batch]
        if missing:
            raise ValueError(f"batch is missing {missing}; a batch holds {list(BATCH_KEYS)}")
        b = {k: torch.as_tensor(batch[k], device=self.device) for k in BATCH_KEYS}
        batch_size = b["obs"].shape[0]
        for k, x in b.items():
            if x.shape[0] != batch_size:
                raise ValueError(f"batch[{k!r}] has {x.shape[0]} samples, batch['obs'] has {batch_size}")

        # Standardize advantages once over the whole batch, like RLlib (CleanRL does it per
        # minibatch); the floor on the std keeps a constant-advantage batch finite.
        b_advantages = b["advantages"]
        if cfg.norm_adv:
            std = b_advantages.std(correction=0).clamp_min(1e-4)
            b_advantages = (b_advantages - b_advantages.mean()) / std
        b["advantages"] = b_advantages

        # Optimizing the policy and value network
        kl_coef = self.kl_coef
        totals: dict[str, Tensor] = {}
        num_minibatches = 0
        for epoch in range(cfg.num_epochs):
            b_inds = torch.randperm(batch_size, generator=generator).to(self.device)
            for start in range(0, batch_size, cfg.minibatch_size):
                mb_inds = b_inds[start : start + cfg.minibatch_size]
                mb = {k: x[mb_inds] for k, x in b.items()}
                loss, stats = ppo_loss(
                    self.model,
                    mb,
                    clip_coef=cfg.clip_coef,
                    clip_vloss=cfg.clip_vloss,
                    vf_clip=cfg.vf_clip,
                    vf_coef=cfg.vf_coef,
                    ent_coef=cfg.ent_coef,
                    kl_coef=kl_coef,
                )
                # Fail before the step: one NaN gradient would poison every weight and Adam moment.
                if not torch.isfinite(loss):
                    bad = [k for k, v in stats.items() if not torch.isfinite(v)]
                    raise FloatingPointError(
                        f"non-finite PPO loss at iteration {self.iteration}, epoch {epoch}, "
                        f"minibatch starting at {start}: non-finite {bad} "
                        f"({', '.join(f'{k}={stats[k].item()}' for k in bad)})"
                    )

                self.optimizer.zero_grad()
                loss.backward()
                if cfg.max_grad_norm is not None:
                    torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.max_grad_norm)
                self.optimizer.step()

                for k, v in stats.items():
                    totals[k] = totals[k] + v if k in totals else v
                num_minibatches += 1

        # Averages over all minibatches of all epochs, not the last minibatch's values.
        result = {k: (v / num_minibatches).item() for k, v in totals.items()}
        result["explained_variance"] = explained_variance(b["values"], b["returns"])
        result["kl_coef"] = kl_coef
        result["learning_rate"] = cfg.learning_rate

        self.kl_coef = adapt_kl_coef(kl_coef, result["approx_kl"], cfg.kl_target)
        self.iteration += 1
        return result

    # --- state ---------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """What a resumed learner needs to continue exactly: weights, Adam state, kl_coef, iteration, generator."""
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "kl_coef": self.kl_coef,
            "iteration": self.iteration,
            "generator_state": self.generator.get_state(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what `state_dict` returned; hyperparameters stay those of this learner's config."""
        self.model.load_state_dict(state["model"])
        optimizer_state = state["optimizer"]
        # Keep this learner's hyperparameters (a resumed job may run with a new learning rate);
        # take only the per-parameter moments and step counts from the saved state.
        optimizer_state = {
            "state": optimizer_state["state"],
            "param_groups": [
                {**saved, **{k: v for k, v in current.items() if k != "params"}}
                for saved, current in zip(optimizer_state["param_groups"], self.optimizer.state_dict()["param_groups"])
            ],
        }
        self.optimizer.load_state_dict(optimizer_state)
        self.kl_coef = float(state["kl_coef"])
        self.iteration = int(state["iteration"])
        if state.get("generator_state") is not None:
            self.generator.set_state(state["generator_state"])
