"""Every setting of a training run (:class:`TrainConfig`) and the names of a run folder's files."""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from typing import Any

from efold_lib.common import NAME_PATTERN, check_reward_lead, finite_or_none
from efold_lib.reward_progress import check_reward_progress

CHECKPOINT = "checkpoint.pt"
PREVIOUS_CHECKPOINT = "checkpoint.prev.pt"
PROGRESS = "progress.csv"
ALGO_NAMES: tuple[str, ...] = ("ddpg", "sac", "tqc")
"""The learners a run can use (:data:`efold_lib.training.extensions.ALGOS` builds them)."""
TARGET_CLIPS: tuple[str, ...] = ("recipe", "reward_range")
GOAL_STATS: tuple[str, ...] = ("her", "desired")
COLLECTORS: tuple[str, ...] = ("inline", "process")
"""Where a run's rollouts run (:attr:`TrainConfig.collector`)."""
HER_LEADS: tuple[str, ...] = ("rate", "pose", "path")
"""How HER's relabelled goals share the reward's lead (:attr:`TrainConfig.her_lead`)."""
REPLAY = "replay_buffer.npz"
TOP = "top"
PENDING = "pending"
"""Policies exported for the asynchronous validator, removed when their row is written."""
STOP = "STOP"
"""A file of this name in a run folder ends the stage cleanly after the current epoch (checkpoint and replay buffer
written, as when ``max_minutes`` runs out): ``touch runs/<run>/STOP``."""
"""The replay buffer at the end of a stage (plain NumPy arrays, loaded with ``allow_pickle=False``); never shipped."""
PROGRESS_FIELDS = [
    "epoch",
    "env_steps",
    "gradient_steps",
    "wall_clock_s",
    "success_01",
    "success_005",
    "drops",
    "standard_success",
    "standard_drops",
    "actor_loss",
    "critic_loss",
    "env_steps_per_s",
    "learner",
    "validator_note",
]


@dataclass
class TrainConfig:
    """Every setting of a training run (saved in the checkpoint and the shipped policy's sidecar)."""

    reward: str = "dense"
    """``"dense"`` or ``"sparse"``: the paper's two rewards (:mod:`efold_lib.env`)."""
    algo: str = "ddpg"
    """``"ddpg"`` (the paper's method) or ``"tqc"`` / ``"sac"`` (stronger recipes)."""
    seed: int = 0
    """Seed of the networks, the exploration and the environment."""
    epochs: int = 200
    """Epochs to train (the paper: 200)."""
    cycles_per_epoch: int = 50
    """Cycles per epoch (the paper: 50)."""
    episodes_per_cycle: int = 2
    """Episodes collected per cycle (the paper: 2 per worker)."""
    gradient_steps_per_cycle: int = 40
    """Gradient steps after each cycle (the paper: 40)."""
    episode_steps: int = 100
    """Control steps per training episode (0.04 s each)."""
    hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden layer sizes of actor and critic."""
    learning_rate: float = 1e-3
    """Adam learning rate of actor and critic."""
    batch_size: int = 256
    """Transitions per gradient step."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity in transitions."""
    gamma: float = 0.98
    """Discount factor."""
    polyak: float = 0.95
    """Target networks: ``target <- polyak * target + (1 - polyak) * online``, once per cycle (DDPG)."""
    action_noise: float = 0.2
    """Std of the Gaussian exploration noise (actions in [-1, 1])."""
    random_eps: float = 0.3
    """Probability of a uniform random action instead of the noisy policy action."""
    action_l2: float = 1.0
    """Weight of the actor's ``mean(a^2)`` penalty (the public HER recipe's ``action_l2``; actions in [-1, 1]).
    Larger values trade tracking speed for fewer saturated commands and less energy; a resume may change it."""
    her_k: int = 4
    """Relabelled goals per real transition (HER ``future``)."""
    her_goal_motion: bool = False
    """HER relabels with a goal that moves: the block's own later path (the goal of the next state is the pose one
    step further on), so a relabelled goal moves at the rate it carries
    (:class:`efold_lib.training.extensions.GoalMotionHerReplayBuffer`). ``False`` (every run before this field)
    is SB3's HER: one frozen goal per relabelled transition."""
    clip_obs: float = 200.0
    """Raw observation and goal clip before normalisation."""
    clip_norm: float = 5.0
    """Clip of the normalised inputs."""
    learning_starts: int = 1000
    """Env steps collected before the first gradient step (also after a resume that could not restore the buffer)."""
    target_clip: str = "recipe"
    """Clip of the critic's TD target: ``"recipe"`` = ``[-1/(1-gamma), 0]`` as the public HER implementation
    does for every reward (``clip_return``, ``clip_pos_returns``); ``"reward_range"`` = the discounted range of the
    reward, ``[r_min, r_max] / (1-gamma)`` (``[-157, 50]`` for the dense reward), what runs before this field used."""
    dense_scale: float = 1.0
    """``k`` of the dense reward ``-k d + r_b`` (:class:`efold_lib.env.EfoldBlockEnv`); ``1/pi`` with
    ``dense_bonus = 0`` keeps every return inside the recipe's clip ``[-1/(1-gamma), 0]``."""
    dense_bonus: float = 1.0
    """``r_b`` of the dense reward, paid while the error is under 0.05 rad."""
    goal_stats: str = "her"
    """Statistics of the goal normaliser: ``"her"`` = the goals the networks train on, a mix of ``her_k`` achieved
    goals (HER's relabelled goals) per desired goal, as the public implementation's normaliser, which it updates
    with the relabelled goals of each stored episode; ``"desired"`` = the desired goals only (SB3's ``VecNormalize``,
    what runs before this field used). With ``"desired"`` the goal quaternion's x and y, always 0 in a desired
    z-rotation goal, get a std of 1e-4, so a relabelled goal's small tilt reads as +-5 (the clip) and the networks
    can tell relabelled goals from real ones by those two inputs alone."""
    drop_fails: bool = True
    """Score a dropped block (its centre below the env's ``drop_height``) as a failure for every goal, HER's
    relabelled goals included (:class:`efold_lib.env.EfoldBlockEnv` ``drop_fails``). Training episodes go on after a
    drop; without this (upstream's reward, what runs before this field used) a block lying still on the floor
    achieves every goal HER relabels from its pose, so after a drop the relabelled transitions earn 0 (sparse: success)
    for the rest of the episode, and dropping the block is a way to collect reward."""
    sparse_threshold: float = 0.1
    """Rotation error (rad) under which the sparse reward pays 0 instead of -1 (:class:`efold_lib.env.EfoldBlockEnv`
    ``sparse_threshold``); 0.1 is upstream's and the paper's. The validation still records success at 0.1 and 0.05
    rad whatever this is. A run resumed with another value re-scores the restored replay buffer's stored rewards
    (:func:`rescore_replay_buffer`), so no transition keeps the old reward."""
    keep_buffer: bool = True
    """Write the replay buffer next to the checkpoint at the end of each stage (``replay_buffer.npz``, about
    1.3 kB per transition) and restore it on resume, so a staged run does not restart from an empty buffer."""
    keep_top: int = 5
    """Keep the exported policies of this many best-validated epochs in ``top/epoch_NNNN`` of the run folder (0: none),
    so the final pick can be re-validated on a held-out selection set (:func:`efold_lib.evaluate.rank_policies`)
    instead of trusting the single noisy maximum of the training validation."""
    human_goals: bool = True
    """Draw each episode's goal trajectory from :class:`efold_lib.goals.HumanLike` (else upstream's held goal)."""
    human_fraction: float = 1.0
    """With ``human_goals``: the fraction of training episodes that get a human-like moving goal; the others get
    upstream's one held goal (``train --goals mixed --human-fraction F``). 1.0 is the paper's curriculum. A mix keeps
    the held-goal skill the validation measures while the moving goals teach tracking (the sinusoid protocol)."""
    human_max_speed: float = 2.0
    """Maximum goal speed of the human-like generator (rad/s; ``train --human-max-speed``). The default 2.0 is below
    the fastest sinusoid of the metrics protocol, ``alpha * omega * 25 Hz`` = 2.5 rad/s at (1 rad, 0.1 rad/step), so a
    policy trained at 2.0 never saw a goal that fast; 3.0 covers every protocol condition."""
    jump_fraction: float = 0.0
    """With ``human_goals`` and ``human_fraction < 1``: the share of the held-goal episodes whose goal jumps, held
    goals each kept 20-50 steps and then replaced by a uniform random one (:func:`efold_lib.goal_moves.held_jumps`).
    Upstream's one held goal asks for a large step only from the reset pose; these ask for it from a block that has
    been holding a goal, as a large step and the validation's later goals do. 0.0 (every run before this field): none,
    and the episodes' random draws are those of a run without the field."""
    recovery_fraction: float = 0.0
    """With ``human_goals``: the share of training episodes that start from a recorded hard moment of a
    teleoperation session (a state of ``recovery_states``, the block tipped on the palm) instead of the settled
    reset pose, with a human-like goal that starts at the goal the operator sent then. The policy practises
    getting the block back from where stalls begin. 0.0 (every run before this field): none, and the episodes'
    random draws are those of a run without the field."""
    recovery_states: str = ""
    """With ``recovery_fraction > 0``: the state bank those episodes start from, a path relative to the repository
    (:mod:`efold_lib.sim_state`; ``python -m efold_lib recovery-states`` writes one). Not read at a fraction of 0,
    so ``--recovery-fraction 0`` is a recipe's control. Empty: none."""
    goal_rate: bool = False
    """Give the policy the end effect's rotational speed: the goals get an eighth entry, the goal's rate and the
    block's own (rad/s; :class:`efold_lib.env.EfoldBlockEnv` ``goal_rate``). HER relabels it with the block's rate,
    so relabelled goals stay consistent. ``False`` (every run before this field) keeps upstream's 7-entry goals."""
    goal_rate_gain: float = 1.0
    """With ``goal_rate``: the networks see the goal's rate (normalised and clipped like every input) times this gain
    (:class:`efold_lib.training.extensions.ObsGoalExtractor`). Under Adam a weight moves about one learning rate per
    step whatever its input's scale, so a gain of k lets the rate's first-layer weights change the action k times
    faster than the other inputs' weights do, while every other input learns as before. The exported policy folds
    the gain into its first layer, so it is an ordinary policy. 1.0 (every run before this field): no gain."""
    reward_lead_s: float = 0.0
    """With ``goal_rate``: score the reward against the goal led this many seconds along its rate (the env's
    ``reward_lead_s``; a relabelled goal is led by the block's own rate), so being where the goal is going pays and
    the rate becomes worth reading. The validation still scores the goal itself. 0.0 (every run before this field):
    the paper's reward. A resume with another value re-scores the restored buffer's stored rewards."""
    her_lead: str = "rate"
    """With ``reward_lead_s > 0``, how HER's relabelled goals are led by the reward
    (:class:`efold_lib.training.her.EfoldHerReplayBuffer`); real transitions keep the env's led reward either way,
    and the goal the networks see is SB3's relabelled goal (the block's pose and rate at a later step) in all three:

    * ``"rate"`` (every run before this field): as a real goal, led ``reward_lead_s`` along the rate it carries,
      the block's own rate at the step it was reached. On a held step that asks the block to be past the pose it
      reached mid-swing, which pays for carrying speed through the goal.
    * ``"pose"``: not led: scored against the pose itself (its rate read as 0 by the reward only), so only the real
      goals, the ones the goal source moves, pay for leading.
    * ``"path"``: led along the block's own later path: scored against the pose the block reached ``reward_lead_s``
      after it (interpolated about z between control steps; the episode's last pose past its end). So the reward asks
      for where the block really went next, which a moving goal's lead predicts and a stopping swing does not
      overshoot."""
    reward_progress: float = 0.0
    """With ``goal_rate``: add to every step's reward this much per rad the block turns towards the scored goal while
    it is outside the success edge, charged the same for turning away (the env's ``reward_progress``,
    :mod:`efold_lib.reward_progress`; at most 2 per rad, so every sparse reward stays at most 0). A potential-like
    term: a large swing pays at every step instead of only at its end. 0.0 (every run before this field): none. A
    resume with another value re-scores the restored buffer's stored rewards."""
    init_from: str = ""
    """Start a new run's networks, optimisers and input normaliser from the committed checkpoint of run
    ``data/checkpoints/<init_from>/`` instead of at random (``""``: from scratch). Used only when the run folder has
    no checkpoint of its own. A ``goal_rate`` run started from a 7-entry run gets zero input weights for the rate, so
    it begins acting as its parent does (:func:`efold_lib.training.warmstart.warm_start`)."""
    eval_every: int = 1
    """Run the validation every this many epochs (the paper: 1)."""
    val_trials: int = 50
    """Trials of the sequential-goal validation (the paper: 50)."""
    val_standard_episodes: int = 50
    """Standard single-goal episodes evaluated alongside."""
    val_seed: int = 10_000
    """First seed of the (fixed) validation trials."""
    n_envs: int = 1
    """Environments stepped in parallel (``SubprocVecEnv``, one process each; 1: in-process ``DummyVecEnv``). The
    cycle's ``episodes_per_cycle`` episodes are shared out among them, like the paper's MPI workers."""
    threads: int = 1
    """torch threads of this run (two runs fill a 2-core machine)."""
    precision: str = "fp32"
    """Arithmetic of the DDPG learner: ``"fp32"``; ``"bf16"`` autocast for the matrix products on CPUs with bf16
    matrix units; or ``"bf16critic"``, bf16 for the critic's and target networks' products with the actor's own
    gradient in fp32 (weights, Adam state, targets and losses stay fp32; :mod:`efold_lib.learner`). Without such
    units a run falls back to fp32 with one printed line."""
    compile: bool = True
    """Compile the DDPG gradient step with ``torch.compile`` (:class:`efold_lib.learner.CompiledEfoldDDPG`; a compile
    failure falls back to eager with one printed line). ``False`` with ``precision="fp32"`` is the eager learner of
    :class:`EfoldDDPG`, the path every run before this field used."""
    async_validation: bool = False
    """Validate each epoch's exported actor in a second process (:class:`efold_lib.validator.AsyncValidator`) while
    training goes on, instead of stopping for it. Helps one run's wall clock on a machine with a free core; with two
    runs already filling both cores it only moves the same core-seconds around."""
    collector: str = "inline"
    """Where the rollouts run: ``"inline"``, SB3's way (collect a cycle, then train on it, in this process), or
    ``"process"``, a worker process that collects the next cycle with the current actor while this one trains
    (:mod:`efold_lib.training.collector`; DDPG on one environment). ``"process"`` lets one run use both cores, at
    the price of acting with the actor of one cycle earlier; it saves no core-seconds."""
    recipe: str = ""
    """The recipe file this run was made from (:mod:`efold_lib.recipes`; ``""``: settings given by hand). It names
    the run folder, the curve and the policy (:func:`run_name`)."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """The settings given on the command line over the recipe's (field -> value), recorded in the curve's name
    (:func:`run_name`, except :data:`OPERATIONAL` ones) and in every sidecar."""

    @property
    def steps_per_epoch(self) -> int:
        return self.cycles_per_epoch * self.episodes_per_cycle * self.episode_steps

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        d["overrides"] = {k: list(v) if isinstance(v, tuple) else v for k, v in self.overrides.items()}
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in d.items() if k in known}
        # a run saved before the field: what it was trained with (for sparse the two clips are the same)
        kw.setdefault("target_clip", "recipe" if kw.get("reward") == "sparse" else "reward_range")
        kw.setdefault("goal_stats", "desired")
        kw.setdefault("drop_fails", False)
        kw.setdefault("compile", False)  # runs before the compiled learner used the eager one
        if d.get("her_reward_lead") is False:  # the field's first name (two runs of 2026-12-21): HER's goals not led
            kw.setdefault("her_lead", "pose")
        if "hidden" in kw:
            kw["hidden"] = tuple(kw["hidden"])
        return cls(**kw)

    def _validate_rate_settings(self) -> None:
        """The settings that read the goal's rate: its input gain, the reward's lead and HER's share of it."""
        g = finite_or_none(self.goal_rate_gain)
        if g is None or not 0.0 < g <= 1000.0:
            raise ValueError(f"goal_rate_gain must be a number in (0, 1000], got {self.goal_rate_gain!r}")
        if g != 1.0 and not self.goal_rate:
            raise ValueError("goal_rate_gain scales the goal's rate input: it needs goal_rate")
        check_reward_lead(self.reward_lead_s, self.goal_rate)
        check_reward_progress(self.reward_progress, self.goal_rate)
        if self.her_lead not in HER_LEADS:
            raise ValueError(f"her_lead must be one of {', '.join(HER_LEADS)}, got {self.her_lead!r}")
        if self.her_lead != "rate" and not self.reward_lead_s:
            raise ValueError(f"her_lead {self.her_lead!r} shares the reward lead with HER: it needs reward_lead_s > 0")

    def _validate_episode_shares(self) -> None:
        """The shares of the training episodes: moving goals, held goals that jump, starts from a state bank."""
        for name in ("human_fraction", "jump_fraction"):  # shares of the training episodes
            share = getattr(self, name)
            if not (isinstance(share, (int, float)) and 0.0 <= float(share) <= 1.0):
                raise ValueError(f"{name} must be a number in [0, 1], got {share!r}")
        if self.jump_fraction and not (self.human_goals and float(self.human_fraction) < 1.0):
            raise ValueError(
                "jump_fraction > 0 needs human_goals and human_fraction < 1 (it acts on held-goal episodes)"
            )
        r = self.recovery_fraction
        if not (isinstance(r, (int, float)) and not isinstance(r, bool) and 0.0 <= float(r) <= 1.0):
            raise ValueError(f"recovery_fraction must be a number in [0, 1], got {r!r}")
        if not isinstance(self.recovery_states, str) or (r and not (self.human_goals and self.recovery_states)):
            raise ValueError("recovery_fraction > 0 needs human_goals and a recovery_states bank (a path)")

    def validate(self) -> None:
        if self.reward not in ("dense", "sparse"):
            raise ValueError(f"reward must be dense or sparse, got {self.reward!r}")
        if self.algo not in ALGO_NAMES:
            raise ValueError(f"algo must be one of {sorted(ALGO_NAMES)}, got {self.algo!r}")
        for name in (
            "epochs",
            "cycles_per_epoch",
            "episodes_per_cycle",
            "episode_steps",
            "batch_size",
            "eval_every",
            "n_envs",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.target_clip not in TARGET_CLIPS:
            raise ValueError(f"target_clip must be one of {', '.join(TARGET_CLIPS)}, got {self.target_clip!r}")
        if not (isinstance(self.sparse_threshold, (int, float)) and 0.0 < float(self.sparse_threshold) < math.pi):
            raise ValueError(f"sparse_threshold must be a number in (0, pi) rad, got {self.sparse_threshold!r}")
        self._validate_episode_shares()
        if not (
            isinstance(self.human_max_speed, (int, float))
            and not isinstance(self.human_max_speed, bool)
            and math.isfinite(self.human_max_speed)
            and 0.0 < float(self.human_max_speed) <= 20.0
        ):
            raise ValueError(f"human_max_speed must be a number in (0, 20] rad/s, got {self.human_max_speed!r}")
        if not isinstance(self.drop_fails, bool):
            raise ValueError(f"drop_fails must be True or False, got {self.drop_fails!r}")
        if self.goal_stats not in GOAL_STATS:
            raise ValueError(f"goal_stats must be one of {', '.join(GOAL_STATS)}, got {self.goal_stats!r}")
        if not (math.isfinite(self.dense_scale) and self.dense_scale > 0 and math.isfinite(self.dense_bonus)):
            raise ValueError(
                f"dense_scale must be finite and > 0 and dense_bonus finite, got {self.dense_scale!r}, "
                f"{self.dense_bonus!r}"
            )
        if not (
            isinstance(self.action_l2, (int, float))
            and not isinstance(self.action_l2, bool)
            and math.isfinite(self.action_l2)
            and self.action_l2 >= 0
        ):
            raise ValueError(f"action_l2 must be a finite number >= 0, got {self.action_l2!r}")
        for name in ("learning_rate", "gamma", "polyak"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        self._validate_rate_settings()
        if self.precision not in ("fp32", "bf16", "bf16critic"):
            raise ValueError(f"precision must be fp32, bf16 or bf16critic, got {self.precision!r}")
        for name in ("compile", "async_validation", "goal_rate", "her_goal_motion"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if not isinstance(self.init_from, str) or not re.fullmatch(f"{NAME_PATTERN}|", self.init_from):
            raise ValueError(f"init_from must be a run name of data/checkpoints/ (or empty), got {self.init_from!r}")
        if not isinstance(self.recipe, str) or not re.fullmatch(r"[a-z0-9][a-z0-9._-]*|", self.recipe):
            raise ValueError(
                f"recipe must be a lower-case name of letters, digits, '.', '_' or '-', got {self.recipe!r}"
            )
        if self.collector not in COLLECTORS:
            raise ValueError(f"collector must be one of {', '.join(COLLECTORS)}, got {self.collector!r}")
        if self.collector == "process" and (self.algo != "ddpg" or self.n_envs != 1):
            raise ValueError("collector 'process' runs DDPG on one environment (algo ddpg, n_envs 1)")
        if self.episodes_per_cycle % self.n_envs:
            raise ValueError(
                f"episodes_per_cycle ({self.episodes_per_cycle}) must be a multiple of n_envs ({self.n_envs})"
            )
