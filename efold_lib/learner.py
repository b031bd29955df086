"""The fast learner: DDPG's gradient step compiled with ``torch.compile``, optionally in bf16 autocast.

:class:`CompiledEfoldDDPG` is an SB3 extension, a subclass of :class:`efold_lib.train.EfoldDDPG` that replaces only
its :meth:`train` (the gradient steps of one cycle). Everything else (rollouts, HER, the target update once per
cycle, checkpoints) is the parent's. The mathematics of the step is the parent's too:

* critic: ``L_Q = mean((Q(s, a) - clip(r + gamma (1 - done) Q'(s', mu'(s')), lo, hi))^2)``;
* actor: ``L_mu = -mean(Q(s, mu(s))) + action_l2 * mean(mu(s)^2)``;

what changes is how it runs:

* ``compile=True``: the two loss functions (forward and, through AOTAutograd, backward) are compiled by
  ``torch.compile`` once, at the first cycle (about 15-40 s on this 2-core CPU). A compile that fails falls back
  to eager with one printed line;
* ``precision="bf16"``: the matrix products run in bfloat16 autocast (AMX / AVX-512 BF16 through oneDNN); the
  weights, the Adam state, the targets and the losses stay float32 (the autocast outputs are cast back to
  float32 before the TD target and the losses are formed). On a CPU without bf16 matrix units the learner falls
  back to fp32 with one printed line (:func:`resolve_precision`);
* ``precision="bf16critic"``: bf16 for the critic's and the target networks' products only; the actor's own
  forward and backward in the actor loss stay fp32. On trained runs' batches (three runs, three minibatches of
  4,096 transitions each; :mod:`efold_lib.training.grad_agreement`, ``data/results/grad_agreement.md``) full bf16
  bends the actor's gradient most (cosine 0.80-0.99 with fp32; 0.61-0.97 for its first layer) and the critic's
  little (0.9965-1.0); with the actor in fp32 the actor's gradient keeps a cosine of 0.992-0.997;
* Adam runs its fused CPU kernel, and the per-step losses are summed as tensors (no ``.item()`` per step).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch as th
import torch.nn.functional as F

PRECISIONS: tuple[str, ...] = ("fp32", "bf16", "bf16critic")
"""The learner's arithmetic: ``fp32`` everywhere; bf16 autocast for every matrix product (``bf16``); or bf16 for
the critic's and the target actor's products with the actor's own forward and backward in fp32 (``bf16critic``)."""

BF16_PRECISIONS: tuple[str, ...] = ("bf16", "bf16critic")
"""The precisions that need bf16 matrix units."""

_CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_bf16_units(cpuinfo: str | Path = "/proc/cpuinfo") -> bool:
    """Whether this CPU has bf16 matrix units (``amx_bf16`` or ``avx512_bf16`` among its flags) and torch's oneDNN
    can use them. ``False`` where ``/proc/cpuinfo`` cannot be read (not Linux)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return False
    flags: set[str] = set()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[-1].split())
            break
    if not any(f in flags for f in _CPU_BF16_FLAGS):
        return False
    try:
        return bool(th.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def resolve_precision(
    requested: str, supported: Callable[[], bool] | None = None, log: Callable[[str], None] = print
) -> str:
    """The precision a run will use: ``requested``, or ``fp32`` (with one line through ``log``) when ``bf16`` is
    asked for on a CPU without bf16 matrix units. Raises ``ValueError`` for an unknown precision."""
    if requested not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {requested!r}")
    if requested in BF16_PRECISIONS and not (supported or cpu_bf16_units)():
        log("note: this CPU has no bf16 matrix units (amx_bf16 / avx512_bf16); the learner runs in fp32")
        return "fp32"
    return requested


def _import_parent() -> type:
    from efold_lib.training.extensions import EfoldDDPG

    return EfoldDDPG


def make_losses(
    model: Any, bf16: bool, actor_bf16: bool | None = None
) -> tuple[Callable[..., th.Tensor], Callable[..., th.Tensor]]:
    """The critic and actor loss functions of ``model`` (an :class:`~efold_lib.train.EfoldDDPG`), plain Python
    over its modules, ready for ``torch.compile``. ``bf16`` wraps the critic's and the target networks' calls in
    bf16 autocast; ``actor_bf16`` (default: ``bf16``) the actor's own call in the actor loss. Targets and losses are
    formed in float32."""
    actor_bf16 = bf16 if actor_bf16 is None else actor_bf16
    actor, critic = model.actor, model.critic
    actor_t, critic_t = model.actor_target, model.critic_target
    gamma, l2 = float(model.gamma), float(model.action_l2)
    lo, hi = model.q_clip

    def critic_loss(obs: Any, actions: th.Tensor, next_obs: Any, rewards: th.Tensor, dones: th.Tensor) -> th.Tensor:
        with th.autocast("cpu", dtype=th.bfloat16, enabled=bf16):
            with th.no_grad():
                next_q = critic_t(next_obs, actor_t(next_obs))[0].float()
            q = critic(obs, actions)[0].float()
        with th.no_grad():
            target = (rewards + (1 - dones) * gamma * next_q).clamp(lo, hi)
        return F.mse_loss(q, target)

    def actor_loss(obs: Any) -> th.Tensor:
        with th.autocast("cpu", dtype=th.bfloat16, enabled=actor_bf16):
            pi = actor(obs)
        with th.autocast("cpu", dtype=th.bfloat16, enabled=bf16):
            q = critic.q1_forward(obs, pi)
        pi = pi.float()
        return -q.float().mean() + l2 * pi.pow(2).mean()

    return critic_loss, actor_loss


class CompiledEfoldDDPG(_import_parent()):  # type: ignore[misc]
    """:class:`~efold_lib.train.EfoldDDPG` with a compiled (and optionally bf16) gradient step; see the module
    docstring. ``precision`` is used as given (resolve it first with :func:`resolve_precision`)."""

    def __init__(self, *args: Any, precision: str = "fp32", compile: bool = True, **kwargs: Any) -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        self.precision = precision
        self.compile_step = bool(compile)
        self.compile_fallback: str | None = None
        self._losses: tuple[Callable[..., th.Tensor], Callable[..., th.Tensor]] | None = None
        super().__init__(*args, **kwargs)

    def _use_fused_adam(self) -> None:
        # the fused CPU Adam kernel: the same update in one pass over the tensors (set at every cycle, since loading
        # a checkpoint's optimizer state restores its param_groups)
        for opt in (self.actor.optimizer, self.critic.optimizer):
            for group in opt.param_groups:
                group["fused"], group["foreach"] = True, None

    def _get_losses(self) -> tuple[Callable[..., th.Tensor], Callable[..., th.Tensor]]:
        if self._losses is None:
            closs, aloss = make_losses(self, self.precision in BF16_PRECISIONS, self.precision == "bf16")
            if self.compile_step and self.compile_fallback is None:
                closs, aloss = th.compile(closs, dynamic=False), th.compile(aloss, dynamic=False)
            self._losses = (closs, aloss)
        return self._losses

    def _fall_back_to_eager(self, exc: BaseException) -> None:
        first = (str(exc).splitlines() or [""])[0][:160]
        self.compile_fallback = f"{type(exc).__name__}: {first}"
        print(f"note: torch.compile failed ({self.compile_fallback}); the learner runs eager")
        self._losses = None

    def _step(self, data: Any) -> tuple[th.Tensor, th.Tensor]:
        closs, aloss = self._get_losses()
        critic_loss = closs(data.observations, data.actions, data.next_observations, data.rewards, data.dones)
        self.critic.optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic.optimizer.step()
        actor_loss = aloss(data.observations)
        self.actor.optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor.optimizer.step()
        return critic_loss.detach(), actor_loss.detach()

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        from stable_baselines3.common.utils import polyak_update

        self._np_actor = None
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        self._use_fused_adam()
        c_sum = a_sum = th.zeros(())
        for _ in range(gradient_steps):
            self._n_updates += 1
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            try:
                c, a = self._step(data)
            except Exception as exc:  # a compile failure shows at the first call: go on eager
                if not self.compile_step or self.compile_fallback is not None or _is_numeric_error(exc):
                    raise
                self._fall_back_to_eager(exc)
                c, a = self._step(data)
            c_sum, a_sum = c_sum + c, a_sum + a
        if gradient_steps > 0:
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
            self.last_losses = {
                "actor_loss": float(a_sum) / gradient_steps,
                "critic_loss": float(c_sum) / gradient_steps,
            }
            if not all(math.isfinite(v) for v in self.last_losses.values()):
                raise FloatingPointError(f"non-finite training loss {self.last_losses}")
            self.logger.record("train/actor_loss", self.last_losses["actor_loss"])
            self.logger.record("train/critic_loss", self.last_losses["critic_loss"])
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")


def _is_numeric_error(exc: BaseException) -> bool:
    return isinstance(exc, (FloatingPointError, ValueError)) and "non-finite" in str(exc)
