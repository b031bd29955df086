"""The telemanipulation environment: a Shadow hand that makes its block follow an end-effect goal.

Built on gymnasium-robotics' ``HandManipulateBlockRotateZ-v1`` (MuJoCo, Shadow
Dexterous Hand, 20 position actuators, 24 joints, 20 physics substeps of 2 ms,
so one control step is ``dt = 0.04 s`` and control runs at 25 Hz). What EFOLD
needs on top of the upstream task:

* the **end-effect goal** is a z angle (rad) that may change at *any* step:
  :meth:`EfoldBlockEnv.set_goal`, or a *goal source* (a callable of the step
  index, see :mod:`efold_lib.goals`) that drives it during an episode;
* the paper's two rewards, ``"sparse"`` and ``"dense"`` (below), vectorised in
  :meth:`EfoldBlockEnv.compute_reward` for Hindsight Experience Replay;
* a **block drop** is detected at every step (upstream only checks at reset)
  and ends the episode;
* **no silent faults**: a non-finite or wrongly shaped action raises
  ``ValueError`` before it reaches MuJoCo; MuJoCo's divergence warnings (bad
  qpos/qvel/qacc, which MuJoCo answers with a silent state reset) and a
  non-finite state end the episode with ``info["diverged"] = True`` and a
  logged warning;
* a top-down camera for the notebooks and the camera sensor (the model has none).

Observation (a dict, upstream's layout, so policies trained on the upstream
task run unchanged):

====================  =====  ==============================================  ==========
key                   shape  content                                         units
====================  =====  ==============================================  ==========
``observation``       61     24 robot joint positions                        rad
                             24 robot joint velocities                       rad/s
                             6 block velocity (linear, angular)              m/s, rad/s
                             7 block pose (position xyz, quaternion wxyz)     m, -
``achieved_goal``     7      block pose (position, quaternion wxyz)          m, -
``desired_goal``      7      goal pose: block's reset position, z-rotation   m, -
                             quaternion ``[cos(g/2), 0, 0, sin(g/2)]``
====================  =====  ==============================================  ==========

With ``goal_rate=True`` both goals get an eighth entry, the end effect's rotational speed (the paper's
psi-dot), so a policy can see where the operator is going, not only where they are:

=========================  ==============================================================  ======
entry                      content                                                         units
=========================  ==============================================================  ======
``achieved_goal[7]``       the block's angular velocity about the world z axis (its body-  rad/s
                           frame angular velocity, ``observation[51:54]``, rotated to the
                           world; equal to ``observation[53]`` while the block lies flat)
``desired_goal[7]``        the goal's rate: the rate given to :meth:`EfoldBlockEnv.set_goal`  rad/s
                           (an IMU's gyro) or by a goal source's ``rate_at(t)``, else
                           the causal backward difference of the goal angle,
                           ``(g_{t+1} - g_t) / dt`` (the newest goal minus the
                           one the last step ran with; 0 after a reset). The difference
                           of a goal that changes once per step is the mean rate over
                           that step, half a step (20 ms) behind the newest goal.
=========================  ==============================================================  ======

The rewards read the pose entries only, so HER's relabelled goals stay consistent: a relabelled goal is the
block's own pose *and* rate at a later step. Policies trained on 7-entry goals read the first 7 entries.

Action: ``Box(-1, 1, (20,))``, absolute joint targets of the 20 actuators
scaled to their control ranges (upstream's table of channels applies).
Out-of-range values are clipped; non-finite ones are refused.

Rewards, with ``d = 2 arccos(|<q_a, q_g>|)`` the rotation angle between the
block's and the goal's orientation (rad; the absolute value makes ``q`` and
``-q``, the same rotation, score the same, where upstream's ``2 arccos(w)``
puts them 2 pi apart):

* ``sparse``: ``0`` if ``d < theta`` else ``-1`` (success: ``d < theta``), ``theta = sparse_threshold``
  (default 0.1 rad, upstream's ``rotation_threshold``);
* ``dense``: ``-k d + r_b`` with the scale ``k = dense_scale`` (default 1.0) and the bonus
  ``r_b = dense_bonus`` (default 1.0) when ``d < 0.05`` and 0 otherwise (success: ``d < 0.05``).
  ``dense_scale=1/pi, dense_bonus=0`` puts every reward in ``[-1, 0]``, so every return lies inside the
  public HER recipe's critic clip ``[-1/(1-gamma), 0]``; with the defaults the clip cuts the returns of
  states more than about 1 rad from the goal to the same value, and the bonus's positive returns to 0.

With ``reward_lead_s = tau > 0`` (it needs ``goal_rate``) both rewards score the block against the goal *led*
along its rate: the goal quaternion turned about the world z axis by ``clip(tau * desired_goal[7], +-MAX_LEAD)``
(``MAX_LEAD`` = 0.5 rad, :mod:`efold_lib.common`), where the goal is expected to be ``tau`` seconds on. The
reward then pays for being where the operator is going, which only a policy that reads the rate can earn. A
relabelled goal's rate is the block's own, so HER's goals are led the same way. ``info["rotation_error"]`` and
``is_success`` still compare with the goal itself. The default 0 is the paper's reward.

``reward_progress > 0`` (needs ``goal_rate``) adds a progress term to both rewards (:mod:`efold_lib.reward_progress`).

With ``drop_fails=True`` a block whose achieved-goal z is below ``drop_height`` scores as the
largest error, ``d = pi``, whatever the goal: ``-1`` (sparse) or ``-k pi`` (dense, no bonus). The
rule reads the achieved goal alone (its position is within a few mm of the centre site that drop
detection reads), so HER can apply it to relabelled goals.
Without it (upstream's rule, the default) a block lying still on the floor "achieves" every goal
that HER relabels from its own pose, so a drop followed by reward 0 for the rest of the episode is
a strategy the critic can learn to value.

Timing of goals and rewards: the reward of ``step`` scores the block against
the goal that was active while the action ran (``g_t``); the returned
observation already carries the next goal ``g_{t+1}`` (from the goal source,
or the latest :meth:`set_goal`). So ``reward == compute_reward(
next_obs["achieved_goal"], obs["desired_goal"], info)`` for every transition.

``info`` keys: ``is_success``, ``angle`` (block z angle, rad, continuous:
unwrapped across steps), ``goal_angle`` (rad, as set, the goal active for the
next step), ``step_goal_angle`` (the goal the reward used), ``rotation_error``
(``d``, rad), ``z_error`` (wrapped block z angle minus goal, rad, in
(-pi, pi]), ``tilt`` (rad, in [0, pi]: the angle between the block's own z axis
and the world's; about 0 while it lies on its bottom face, near pi/2 once it has
turned over onto a side, where its z angle no longer means what it did),
``dropped``, ``diverged``, ``step``.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
from collections.abc import Callable, Mapping
from typing import Any, Literal

import gymnasium
import mujoco
import numpy as np
from gymnasium.utils import EzPickle

from efold_lib.common import DT as DT  # re-exported: `from efold_lib.env import DT`
from efold_lib.common import MAX_LEAD, SUCCESS_THRESHOLDS, check_reward_lead, finite_or_none
from efold_lib.env_render import CAMERAS, cached_renderer, camera_view
from efold_lib.reward_progress import PROGRESS_CAP, check_reward_progress, progress_term
from efold_lib.rotations import _distance_scalar as _distance_scalar
from efold_lib.rotations import _quat_mul, _tilt_scalar, _wrap_scalar, _yaw_scalar, turn_about_z, world_z_rate
from efold_lib.rotations import quat_yaw as quat_yaw
from efold_lib.rotations import rotation_distance as rotation_distance
from efold_lib.rotations import wrap_angle as wrap_angle
from efold_lib.rotations import z_quat as z_quat
from efold_lib.sim_state import SimState, check_state

with contextlib.redirect_stderr(io.StringIO()):  # gymnasium_robotics prints an unrelated Adroit notice on import
    from gymnasium_robotics.envs.shadow_dexterous_hand.manipulate_block import MujocoHandBlockEnv

logger = logging.getLogger(__name__)

ENV_ID = "EfoldBlockRotateZ-v0"
"""Gymnasium id of :class:`EfoldBlockEnv` (``gymnasium.make(ENV_ID)`` after ``import efold_lib.env``)."""


N_ACTIONS = 20
SPARSE_THRESHOLD, DENSE_THRESHOLD = SUCCESS_THRESHOLDS
"""Rotation errors (rad) of success: the sparse reward's default (upstream's 0.1) and the dense reward's (0.05)."""
DEFAULT_DROP_HEIGHT = 0.075
"""World z (m) of the block's centre below which it counts as dropped (it rests near 0.17 m on the palm, 0.025 m on
the floor)."""

RewardType = Literal["dense", "sparse"]
GoalSource = Callable[[int], float]

_DIVERGENCE_WARNINGS = (
    int(mujoco.mjtWarning.mjWARN_BADQACC),
    int(mujoco.mjtWarning.mjWARN_BADQPOS),
    int(mujoco.mjtWarning.mjWARN_BADQVEL),
)


class EfoldBlockEnv(MujocoHandBlockEnv):
    """Goal-conditioned Shadow-hand block rotation with a live end-effect goal (see the module docstring).

    Args:
        reward: ``"dense"`` or ``"sparse"`` (the paper's two rewards).
        max_steps: episode length in control steps (0.04 s each); ``None`` for no limit.
        render_mode: ``None`` or ``"rgb_array"``.
        width, height: size of rendered frames in pixels.
        camera: ``"side"`` (upstream's view, the goal shown as a ghost block beside the hand) or ``"top"``.
        goal_source: default goal source for every episode (callable ``step -> angle``; one with a
            ``rate_at(step)`` method also gives the goal's measured rate), or ``None`` for upstream's standard
            task (one random goal held for the episode).
        initial_angle: default initial block z angle (rad), or ``None`` for uniform in (-pi, pi).
        dense_bonus: ``r_b`` of the dense reward, given when the error is under 0.05 rad.
        dense_scale: ``k`` of the dense reward ``-k d + r_b`` (> 0).
        drop_height: world z (m) of the block's centre below which it is dropped.
        terminate_on_drop: end the episode when the block drops (default, for evaluation and
            teleoperation). Training sets it False, as upstream: the episode goes on with the block
            on the floor and keeps scoring, so dropping can never look like an escape from
            negative rewards (with termination, an early drop ends the stream of -1 or -d rewards).
        drop_fails: score a block below ``drop_height`` as a failure for every goal (see the module
            docstring); default False, upstream's reward.
        sparse_threshold: rotation error (rad) under which the sparse reward pays 0 instead of -1, in
            (0, pi); default 0.1, upstream's ``rotation_threshold``. A smaller one (0.05) asks for precision.
        goal_rate: append the goal's and the block's rotational speed (rad/s) to the goals (8 entries, see the
            module docstring); default False, upstream's 7-entry goals.
        reward_lead_s: score the rewards against the goal led ``reward_lead_s`` seconds along its rate (see the
            module docstring), in ``[0, MAX_REWARD_LEAD_S]``; needs ``goal_rate``. Default 0: the goal itself.
        reward_progress: per rad turned towards the goal outside the edge (:mod:`efold_lib.reward_progress`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(
        self,
        reward: RewardType = "dense",
        max_steps: int | None = 100,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        camera: Literal["side", "top"] = "side",
        goal_source: GoalSource | None = None,
        initial_angle: float | None = None,
        dense_bonus: float = 1.0,
        drop_height: float = DEFAULT_DROP_HEIGHT,
        terminate_on_drop: bool = True,
        dense_scale: float = 1.0,
        drop_fails: bool = False,
        sparse_threshold: float = SPARSE_THRESHOLD,
        goal_rate: bool = False,
        reward_lead_s: float = 0.0,
        reward_progress: float = 0.0,
    ) -> None:
        if reward not in ("dense", "sparse"):
            raise ValueError(f"reward must be 'dense' or 'sparse', got {reward!r}")
        if max_steps is not None and int(max_steps) < 1:
            raise ValueError(f"max_steps must be >= 1 or None, got {max_steps!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.reward = reward
        self.max_steps = None if max_steps is None else int(max_steps)
        self.camera = camera
        if not (math.isfinite(float(dense_bonus)) and math.isfinite(float(dense_scale)) and float(dense_scale) > 0):
            raise ValueError(
                f"dense_bonus must be finite and dense_scale finite and > 0, got {dense_bonus!r}, {dense_scale!r}"
            )
        self.dense_bonus = float(dense_bonus)
        self.dense_scale = float(dense_scale)
        self.drop_height = float(drop_height)
        self.terminate_on_drop = bool(terminate_on_drop)
        self.drop_fails = bool(drop_fails)
        try:
            thr = float(sparse_threshold)
        except (TypeError, ValueError):
            thr = float("nan")
        if not 0.0 < thr < math.pi:
            raise ValueError(f"sparse_threshold must be a number in (0, pi) rad, got {sparse_threshold!r}")
        self.sparse_threshold = thr
        self.goal_rate = bool(goal_rate)
        self.reward_lead_s = check_reward_lead(reward_lead_s, self.goal_rate)
        self.reward_progress = check_reward_progress(reward_progress, self.goal_rate)
        self._rate_given: float | None = None
        self._prev_goal_angle = 0.0
        self._goal_angle = 0.0
        self.default_goal_source = goal_source
        self.default_initial_angle = initial_angle
        self._goal_source: GoalSource | None = None
        self._source_rate_at: Callable[[int], float] | None = None  # the source's measured rate, if it has one
        self._renderers: dict[tuple[int, int, bool], mujoco.Renderer] = {}
        super().__init__(
            target_position="ignore",
            target_rotation="z",
            reward_type="sparse",
            render_mode=None,
            width=width,
            height=height,
        )
        self.render_mode = render_mode
        EzPickle.__init__(
            self,
            reward,
            max_steps,
            render_mode,
            width,
            height,
            camera,
            goal_source,
            initial_angle,
            dense_bonus,
            drop_height,
            terminate_on_drop,
            dense_scale,
            drop_fails,
            sparse_threshold,
            goal_rate,
            reward_lead_s,
            reward_progress,
        )
        self._t = 0
        self._angle = 0.0
        self._yaw = 0.0
        self._goal_angle = 0.0
        self._next_initial_angle: float | None = None
        self._next_state: SimState | None = None
        lo, hi = (-math.pi * self.dense_scale, self.dense_bonus) if reward == "dense" else (-1.0, 0.0)
        x = self.reward_progress * PROGRESS_CAP  # the progress term's largest share either way
        self.reward_range = (lo - x, hi + x if reward == "dense" else hi)

    # ------------------------------------------------------------------ setup
    def _initialize_simulation(self) -> None:
        super()._initialize_simulation()
        self._init_indices()

    def _init_indices(self) -> None:
        m = self.model
        names = [n for n in self._model_names.joint_names if n.startswith("robot")]
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names]
        self._robot_qpos_idx = np.array([m.jnt_qposadr[i] for i in ids])
        self._robot_qvel_idx = np.array([m.jnt_dofadr[i] for i in ids])
        obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "object:joint")
        self._obj_qpos = slice(m.jnt_qposadr[obj], m.jnt_qposadr[obj] + 7)
        self._obj_qvel = slice(m.jnt_dofadr[obj], m.jnt_dofadr[obj] + 6)
        self._center_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "object:center")
        ctrl = m.actuator_ctrlrange
        self._ctrl_center = (ctrl[:, 1] + ctrl[:, 0]) / 2.0
        self._ctrl_half = (ctrl[:, 1] - ctrl[:, 0]) / 2.0

    @property
    def success_threshold(self) -> float:
        """Rotation error (rad) under which a goal counts as achieved for this reward."""
        return DENSE_THRESHOLD if self.reward == "dense" else self.sparse_threshold

    @property
    def step_index(self) -> int:
        """Control steps taken since the last reset."""
        return self._t

    @property
    def block_angle(self) -> float:
        """The block's z angle (rad), continuous (unwrapped) since the reset."""
        return self._angle

    @property
    def goal_angle(self) -> float:
        """The goal z angle (rad) for the next step."""
        return self._goal_angle

    @property
    def goal_rate_value(self) -> float:
        """The goal's rotational speed (rad/s) the next observation carries (``desired_goal[7]`` with ``goal_rate``):
        the rate last given to :meth:`set_goal`, else ``(goal_angle - the last step's goal) / dt``."""
        if self._rate_given is not None:
            return self._rate_given
        return (self._goal_angle - self._prev_goal_angle) / DT

    @property
    def block_rate(self) -> float:
        """The block's angular velocity about the world z axis (rad/s)."""
        q = self.data.qpos[self._obj_qpos]
        return world_z_rate(q[3:7], self.data.qvel[self._obj_qvel][3:6])

    @property
    def block_height(self) -> float:
        """World z (m) of the block's centre."""
        return float(self.data.site_xpos[self._center_site, 2])

    # ------------------------------------------------------------------ rewards
    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any = None) -> np.ndarray:
        """Reward for (batches of) achieved and desired goals, ``(..., 7)`` each (``(..., 8)`` with ``goal_rate``;
        the desired goal's rate is read only with ``reward_lead_s``); see the module docstring."""
        ag, dg = np.asarray(achieved_goal), np.asarray(desired_goal)
        if ag.ndim == 1 and dg.ndim == 1:  # one goal: the same float math as env.step, bit for bit
            q1 = self._reward_goal_quat(dg)
            d1 = _distance_scalar(ag[3:7].astype(np.float64), q1)
            return self._reward_of_distance(d1, float(ag[2])) + self._progress(ag, q1, d1)
        q = self._reward_goal_quat(dg)
        d = rotation_distance(ag[..., 3:7], q)
        if self.drop_fails:  # heights compared in float64, as the one-goal path does (a float32 buffer rounds)
            d = np.where(np.asarray(ag[..., 2], dtype=np.float64) < self.drop_height, np.pi, d)
        if self.reward == "sparse":
            r = -(d >= self.sparse_threshold).astype(np.float64)
        else:
            r = -self.dense_scale * d + self.dense_bonus * (d < DENSE_THRESHOLD)
        r = r + self._progress(ag, q, d) if self.reward_progress else r
        return r if r.ndim else float(r)

    def _progress(self, achieved_goal: np.ndarray, goal_quat: np.ndarray, d: Any) -> Any:
        """The progress term (:mod:`efold_lib.reward_progress`) at rotation distance(s) ``d``; 0 without it."""
        if not self.reward_progress:
            return 0.0
        drop = self.drop_height if self.drop_fails else None
        return progress_term(achieved_goal, goal_quat, d, self.success_threshold, drop, self.reward_progress)

    def _reward_goal_quat(self, desired_goal: np.ndarray) -> np.ndarray:
        """The orientation(s) the reward scores against: the goal's, or with ``reward_lead_s`` the goal led along
        its rate (``(..., 4)``; the distance functions read it in float64 either way)."""
        if not self.reward_lead_s:
            return desired_goal[..., 3:7]
        if desired_goal.shape[-1] != 8:
            raise ValueError("reward_lead_s reads the goal's rate: desired goals need 8 entries (goal_rate)")
        rate = np.asarray(desired_goal[..., 7], dtype=np.float64)
        return turn_about_z(desired_goal[..., 3:7], np.clip(self.reward_lead_s * rate, -MAX_LEAD, MAX_LEAD))

    def _reward_of_distance(self, d: float, z: float) -> float:
        """:meth:`compute_reward` of one step from its rotation distance ``d`` (rad) and the block's z (m)."""
        if self.drop_fails and z < self.drop_height:
            d = math.pi
        if self.reward == "sparse":
            return -1.0 if d >= self.sparse_threshold else 0.0
        return -self.dense_scale * d + (self.dense_bonus if d < DENSE_THRESHOLD else 0.0)

    def compute_terminated(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any) -> Any:
        """Whether an episode ends: MuJoCo diverged, or the block dropped (with ``terminate_on_drop``).

        One ``info`` dict gives one ``bool``; an array (or list) of infos, as HER passes them with ``(N, 7)`` goals,
        gives a bool array of the infos' shape, one value per sample. Without infos nothing ends (``False``, or
        ``False`` per sample for batched goals).
        """
        if isinstance(info, Mapping):
            return self._terminated(info)
        if isinstance(info, (list, tuple, np.ndarray)):
            infos = np.asarray(info, dtype=object)
            return np.array([self._terminated(i) for i in infos.ravel()], dtype=bool).reshape(infos.shape)
        return self._per_sample(achieved_goal, desired_goal, False)

    def _terminated(self, info: Any) -> bool:
        if not isinstance(info, Mapping):
            return False
        return bool(info.get("diverged", False) or (info.get("dropped", False) and self.terminate_on_drop))

    def compute_truncated(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any) -> Any:
        """Whether the time limit is reached (``max_steps``, counted since the reset): a ``bool`` for one goal, the
        same value per sample for batched ``(N, 7)`` goals (the limit does not depend on the goal)."""
        return self._per_sample(achieved_goal, desired_goal, self.max_steps is not None and self._t >= self.max_steps)

    @staticmethod
    def _per_sample(achieved_goal: Any, desired_goal: Any, value: bool) -> Any:
        """``value`` for one goal, or a bool array of the batch's shape for batched goals."""
        shape = np.broadcast_shapes(np.shape(achieved_goal), np.shape(desired_goal))[:-1]
        return np.full(shape, value, dtype=bool) if shape else bool(value)

    def _is_success(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        d = rotation_distance(np.asarray(achieved_goal)[..., 3:7], np.asarray(desired_goal)[..., 3:7])
        return (d < self.success_threshold).astype(np.float32)

    # ------------------------------------------------------------------ goals
    def _goal_pose(self, angle: float) -> np.ndarray:
        goal = np.empty(7)
        goal[:3] = self._goal_position
        goal[3:] = z_quat(angle)
        return goal

    def set_goal(self, angle: float, rate: float | None = None) -> dict[str, np.ndarray]:
        """Set the end-effect goal (z angle, rad) for the next step; returns the updated observation.

        ``rate`` (rad/s) is the goal's rotational speed when the sensor measures it (an IMU's gyro); without it the
        env estimates it from the goal angles (``goal_rate``, see the module docstring). Raises ``ValueError`` for
        a non-finite or non-numeric angle or rate, text and booleans included (it never reaches the goal).
        """
        value = _finite_number(angle, "goal angle")
        self._rate_given = None if rate is None else _finite_number(rate, "goal rate")
        self._goal_angle = value
        self.goal = self._goal_pose(value)
        return self._get_obs()

    def set_goal_source(self, source: GoalSource | None) -> None:
        """Drive the goal from ``source(step)`` from the next step on (``None``: keep the current goal). A source
        with a ``rate_at(step)`` method (:class:`efold_lib.goal_trajectories.GivenRate`) also gives the goal's
        measured rate; otherwise the env estimates it."""
        self._goal_source = source
        self._source_rate_at = getattr(source, "rate_at", None)

    def _goal_from_source(self, t: int) -> None:
        assert self._goal_source is not None
        rate_at = self._source_rate_at
        self.set_goal(self._goal_source(t), None if rate_at is None else rate_at(t))

    # ------------------------------------------------------------------ reset
    def _reset_sim(self) -> bool:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.time = self.initial_time
        if self._next_state is not None:  # a given state (reset option initial_state): no draws, no settling
            d.qpos[:], d.qvel[:], d.ctrl[:] = self._next_state.qpos, self._next_state.qvel, self._ctrl_center
            mujoco.mj_forward(m, d)
            return True
        d.qpos[:] = self.initial_qpos
        d.qvel[:] = self.initial_qvel
        mujoco.mj_forward(m, d)
        qpos = d.qpos[self._obj_qpos].copy()
        pos, quat = qpos[:3], qpos[3:]
        if self._next_initial_angle is None:
            angle = self.np_random.uniform(-np.pi, np.pi)
        else:
            angle = self._next_initial_angle
        # Same draws in the same order as upstream, so seeded standard episodes match RotateZ-v1.
        quat = _quat_mul(quat, z_quat(angle))
        pos = pos + self.np_random.normal(size=3, scale=0.005)
        d.qpos[self._obj_qpos] = np.concatenate([pos, quat / np.linalg.norm(quat)])
        d.ctrl[:] = self._ctrl_center
        for _ in range(10):
            mujoco.mj_step(m, d, nstep=self.n_substeps)
        mujoco.mj_forward(m, d)
        return bool(d.site_xpos[self._center_site, 2] > 0.04)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset; ``options`` may hold ``initial_angle`` (rad), ``goal_angle`` (rad) or ``goal_source`` (callable).

        Without a goal option the episode gets upstream's goal: uniform in (-pi, pi), held. ``initial_state`` (a
        :class:`efold_lib.sim_state.SimState` or ``{"qpos", "qvel"}``, checked) starts from that simulator state
        instead of the settled reset pose, with no initial-pose draws; it excludes ``initial_angle``.
        """
        options = dict(options or {})
        unknown = set(options) - {"initial_angle", "goal_angle", "goal_source", "initial_state"}
        if unknown:
            raise ValueError(f"unknown reset options: {sorted(unknown)}")
        state = options.get("initial_state")
        if state is not None and options.get("initial_angle") is not None:
            raise ValueError("reset options initial_state and initial_angle exclude each other")
        self._next_state = None if state is None else check_state(state, self.model.nq, self.model.nv)
        initial = None if state is not None else options.get("initial_angle", self.default_initial_angle)
        if initial is not None:
            initial = float(initial)
            if not math.isfinite(initial):
                raise ValueError(f"initial_angle must be finite, got {options['initial_angle']!r}")
        self._next_initial_angle = initial
        super().reset(seed=seed)  # resets the sim, samples upstream's goal (one uniform draw)
        qpos = self.data.qpos[self._obj_qpos]
        self._goal_position = qpos[:3].copy()
        self._t = 0
        self._yaw = float(quat_yaw(qpos[3:]))
        self._angle = self._yaw if initial is None else initial + float(wrap_angle(self._yaw - initial))
        self.set_goal_source(options.get("goal_source", self.default_goal_source))
        if self._goal_source is not None:
            self._goal_from_source(0)
        elif "goal_angle" in options:
            self.set_goal(options["goal_angle"])
        else:
            self.set_goal(float(quat_yaw(self.goal[3:])))
        self._prev_goal_angle = self._goal_angle  # no goal history yet: the estimated rate starts at 0
        self._warnings = self._warning_counts()
        obs = self._get_obs()
        return obs, self._info(obs["achieved_goal"][:7], self.goal, self._goal_angle, False, False)

    # ------------------------------------------------------------------ step
    def _warning_counts(self) -> tuple[int, ...]:
        w = self.data.warning
        return tuple([w[i].number for i in _DIVERGENCE_WARNINGS])

    def _validate_action(self, action: Any) -> np.ndarray:
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(
                f"action must be a numeric array of shape ({N_ACTIONS},), got {type(action).__name__}"
            ) from None
        if a.shape != (N_ACTIONS,):
            raise ValueError(f"action must have shape ({N_ACTIONS},), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action has non-finite entries at {np.flatnonzero(~np.isfinite(a)).tolist()}")
        return np.clip(a, -1.0, 1.0)

    def step(self, action: Any):
        a = self._validate_action(action)
        d = self.data
        d.ctrl[:] = self._ctrl_center + a * self._ctrl_half
        mujoco.mj_step(self.model, d, nstep=self.n_substeps)
        self._t += 1
        counts = self._warning_counts()
        diverged = counts != self._warnings or not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all())
        self._warnings = counts
        if diverged:
            logger.warning(
                "MuJoCo diverged at step %d (warnings bad qacc/qpos/qvel: %s); the episode ends.", self._t, counts
            )
        obs = self._get_obs()
        achieved = obs["achieved_goal"][:7]
        step_goal, step_goal_angle = self.goal, self._goal_angle
        yaw = _yaw_scalar(achieved[3:])
        self._angle += _wrap_scalar(yaw - self._yaw)
        self._yaw = yaw
        dropped = (not diverged) and self.block_height < self.drop_height
        dist = _distance_scalar(achieved[3:], step_goal[3:])
        reward_dist, reward_quat = dist, step_goal[3:]
        if self.reward_lead_s:  # the goal and rate the action ran with: the goal has not moved on yet
            reward_quat = self._reward_goal_quat(self._desired_goal())
            reward_dist = _distance_scalar(achieved[3:], reward_quat)
        reward = self._reward_of_distance(reward_dist, float(achieved[2]))
        reward += self._progress(obs["achieved_goal"], reward_quat, reward_dist) if self.reward_progress else 0.0
        ends = diverged or (dropped and self.terminate_on_drop)
        if self._goal_source is not None and not ends:
            self._goal_from_source(self._t)
        self._prev_goal_angle = step_goal_angle
        obs["desired_goal"] = self._desired_goal()
        info = self._info(achieved, step_goal, step_goal_angle, dropped, diverged, dist)
        terminated = bool(ends)
        truncated = self.compute_truncated(achieved, self.goal, info)
        return obs, reward, terminated, truncated, info

    def _info(
        self,
        achieved: np.ndarray,
        goal: np.ndarray,
        goal_angle: float,
        dropped: bool,
        diverged: bool,
        distance: float | None = None,
    ) -> dict[str, Any]:
        d = _distance_scalar(achieved[3:], goal[3:]) if distance is None else distance
        return {
            "is_success": float(d < self.success_threshold),
            "angle": self._angle,
            "goal_angle": self._goal_angle,
            "step_goal_angle": goal_angle,
            "rotation_error": d,
            "z_error": _wrap_scalar(self._yaw - goal_angle),
            "tilt": _tilt_scalar(achieved[3:]),
            "dropped": bool(dropped),
            "diverged": bool(diverged),
            "step": self._t,
        }

    def _get_obs(self) -> dict[str, np.ndarray]:
        d = self.data
        achieved = d.qpos[self._obj_qpos].copy()
        observation = np.concatenate(
            [d.qpos[self._robot_qpos_idx], d.qvel[self._robot_qvel_idx], d.qvel[self._obj_qvel], achieved]
        )
        if not np.all(np.isfinite(observation)):  # a diverged state: keep the observation inside its space
            observation = np.nan_to_num(observation, nan=0.0, posinf=0.0, neginf=0.0)
            achieved = observation[-7:].copy()
        if self.goal_rate:
            rate = self.block_rate
            achieved = np.append(achieved, rate if math.isfinite(rate) else 0.0)
        return {"observation": observation, "achieved_goal": achieved, "desired_goal": self._desired_goal()}

    def _desired_goal(self) -> np.ndarray:
        """The goal pose, and with ``goal_rate`` the goal's rate (rad/s) after it."""
        if self.goal_rate:
            return np.append(self.goal, self.goal_rate_value)
        return self.goal.copy()

    # ------------------------------------------------------------------ rendering
    def render(
        self, camera: str | None = None, width: int | None = None, height: int | None = None, antialias: bool = True
    ) -> np.ndarray:
        """An RGB frame ``(height, width, 3)`` uint8 of the hand; ``camera`` ``"side"`` (ghost goal block) or ``"top"``.

        ``antialias=False`` renders without multisampling, about 3x faster with a software OpenGL (the live view).
        Needs an OpenGL context: set ``MUJOCO_GL=egl`` (or ``osmesa``) on a machine without a screen.
        """
        camera = camera or self.camera
        if camera not in CAMERAS:
            raise ValueError(f"camera must be 'side' or 'top', got {camera!r}")
        renderer = cached_renderer(
            self._renderers, self.model, int(width or self.width), int(height or self.height), antialias
        )
        self._place_ghost(visible=camera == "side")
        renderer.update_scene(self.data, camera=camera_view(camera, self.data.qpos[self._obj_qpos][:3]))
        return renderer.render()

    def _place_ghost(self, visible: bool) -> None:
        """Put upstream's ghost block at the goal orientation beside the hand (only for the view)."""
        target = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, "target:joint")
        adr, dof = self.model.jnt_qposadr[target], self.model.jnt_dofadr[target]
        ghost = self.goal.copy()
        ghost[0] += 0.15 if visible else 10.0
        self.data.qpos[adr : adr + 7] = ghost
        self.data.qvel[dof : dof + 6] = 0.0
        mujoco.mj_kinematics(self.model, self.data)

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
        super().close()


def _finite_number(value: Any, what: str) -> float:
    """``value`` as a float if it is a finite number (:func:`efold_lib.common.finite_or_none`), else ``ValueError``."""
    out = finite_or_none(value)
    if out is None:
        raise ValueError(f"{what} must be a finite number, got {value!r}")
    return out


def make_env(
    reward: RewardType = "dense",
    max_steps: int | None = 100,
    render_mode: str | None = None,
    **kwargs: Any,
) -> EfoldBlockEnv:
    """Create the telemanipulation environment (unwrapped, so ``set_goal`` and friends are at hand).

    ``kwargs`` go to :class:`EfoldBlockEnv` (``width``, ``height``, ``camera``, ``goal_source``,
    ``initial_angle``, ``dense_bonus``, ``dense_scale``, ``drop_height``, ``terminate_on_drop``, ``drop_fails``,
    ``sparse_threshold``, ``goal_rate``, ``reward_lead_s``, ``reward_progress``).
    """
    return EfoldBlockEnv(reward=reward, max_steps=max_steps, render_mode=render_mode, **kwargs)


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="efold_lib.env:EfoldBlockEnv", disable_env_checker=False)
