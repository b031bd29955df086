"""Human-offline training: DDPG + Hindsight Experience Replay on human-like goal trajectories.

The paper's recipe (EFOLD section III.C, with the hyper-parameters of the public
PyTorch HER implementation the authors built on), on stable-baselines3:

* SB3 ``DDPG`` + ``HerReplayBuffer`` (``future``, k = 4), 3 x 256 ReLU actor and
  critic, tanh actions, Adam 1e-3, batch 256, buffer 1e6, gamma 0.98;
* an *epoch* is 50 cycles; a cycle is 2 episodes followed by 40 gradient steps
  and **one** soft target update with polyak 0.95 (:class:`EfoldDDPG`);
* exploration: Gaussian action noise 0.2 plus, with probability 0.3, a uniform
  random action (:class:`EfoldDDPG`);
* actor loss ``-Q + 1.0 * mean(a^2)`` (action L2), critic target clipped to
  ``[-1/(1-gamma), 0]`` for both rewards, as the public implementation does
  (``TrainConfig.target_clip``; the first dense run used the dense reward's
  own range, ``[-157, 50]``, and its critic drifted to Q = +28);
* inputs: raw observation and goal clipped to +-200, normalised by running
  mean/std and clipped to +-5 (``VecNormalize`` on ``observation`` and
  ``desired_goal``); the networks see only ``[observation, desired_goal]``
  (68 inputs, :class:`ObsGoalExtractor`), never the achieved goal. The goal's
  statistics are those of the goals the networks train on, HER's relabelled
  achieved goals included, as the public implementation's goal normaliser
  (:class:`HerGoalNormalize`, ``TrainConfig.goal_stats``);
* episodes of 100 steps with a random initial block pose and goals from
  :class:`efold_lib.goals.HumanLike` (the goal moves during the episode).

At the end of every ``eval_every`` epochs the run records the paper's
validation (:func:`efold_lib.evaluate.sequential_validation`) and upstream's
standard single-goal success to ``progress.csv``, exports the policy as
safetensors, and writes an atomic checkpoint (the previous one is kept) that
``train`` resumes from.

``algo="tqc"`` or ``"sac"`` swaps in sb3-contrib's TQC / SB3's SAC with the same
inputs, HER and update ratio (their own target updates and entropy tuning).
"""

from __future__ import annotations

from efold_lib.training.build import (  # noqa: F401
    build_model,
    export_policy,
    make_vec_env,
    q_clip_for,
    reward_kwargs,
)
from efold_lib.training.checkpoints import (  # noqa: F401
    _BUFFER_ARRAYS,
    CheckpointError,
    _atomic_torch_save,
    _atomic_write,
    _optimizers,
    load_checkpoint,
    load_replay_buffer,
    payload_digest,
    read_checkpoint,
    rescore_replay_buffer,
    restore,
    save_checkpoint,
    save_replay_buffer,
)
from efold_lib.training.config import (  # noqa: F401
    CHECKPOINT,
    GOAL_STATS,
    PENDING,
    PREVIOUS_CHECKPOINT,
    PROGRESS,
    PROGRESS_FIELDS,
    REPLAY,
    STOP,
    TARGET_CLIPS,
    TOP,
    TrainConfig,
)
from efold_lib.training.extensions import (  # noqa: F401
    ALGOS,
    EfoldDDPG,
    HerGoalNormalize,
    HumanGoalCurriculum,
    ObsGoalExtractor,
    _tqc_class,
    polyak_update,
)
from efold_lib.training.loop import (  # noqa: F401
    RunResult,
    _buffer_note,
    _keep_top,
    _read_progress,
    _save_policy_dir,
    _write_progress,
    learner_label,
    sidecar_meta,
    train,
    versions,
)
from efold_lib.training.names import (  # noqa: F401
    OPERATIONAL,
    _name_value,
    curve_file_name,
    curve_name,
    run_name,
)
from efold_lib.training.reports import (  # noqa: F401
    REACH_LEVELS,
    _read_curves,
    hours_to_reach,
    seed_table,
    spread_check,
    training_table,
    window_table,
)
from efold_lib.training.sweeps import (  # noqa: F401
    _sweep_job,
    ship,
    ship_curve,
    sweep,
)
