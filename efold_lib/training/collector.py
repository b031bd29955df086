"""Rollouts in a second process, one cycle ahead of the learner (``TrainConfig.collector = "process"``).

With the collector in the loop (``"inline"``, SB3's way) one run alternates: collect a cycle (2 episodes, 200 env
steps), then train on it (40 gradient steps), so one core waits while the other works. :class:`RolloutCollector`
keeps the environment, the input normaliser and the exploration in a worker process that collects cycle ``k + 1``
while the learner trains on cycles up to ``k``:

================  ======================================  ==========================================
cycle ``k``       learner process                         collector process
================  ======================================  ==========================================
start             takes cycle ``k`` (its transitions and  --
                  the normaliser after it), stores them,
                  sends the current actor
then              40 gradient steps on the buffer         collects cycle ``k + 1`` with that actor
================  ======================================  ==========================================

So a cycle is collected with the actor of one :meth:`train` call earlier than in the loop (the learner has trained
on ``k - 1`` cycles, not ``k``): the one change to the learning, which the A/B in ``docs/training.md`` measures.
Everything else is SB3's own code run in the worker: the worker holds an ordinary :class:`EfoldDDPG` of the same
config and seed and calls its ``collect_rollouts`` (random actions before ``learning_starts``, Gaussian noise,
``random_eps``, the normaliser's statistics updates, terminal observations), recording each ``replay_buffer.add``.
The learner replays those calls into its own HER buffer in order and takes the worker's normaliser statistics. With
an actor that does not change (no gradient steps) the learner's buffer holds exactly the transitions the loop's
collector would have stored (``tests/test_collector.py``).

If the worker dies (killed, out of memory), the learner starts a fresh one from its own normaliser and counters
and collects the cycle again, with one printed line; after ``max_restarts`` deaths in a row it raises
:class:`CollectorError`. An exception inside the worker is raised in the learner as :class:`CollectorError` with
the worker's message.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from multiprocessing import get_context
from typing import Any

import numpy as np


class CollectorError(RuntimeError):
    """The rollout collector process failed (its own error, or it died more often than allowed)."""


class _Recorder:
    """Stands in for the replay buffer in the worker: records each ``add`` call's arguments. SB3 hands it fresh
    objects every step (its own copies of the observations, new actions, rewards and infos), and the rows are
    pickled to the learner once per cycle, so nothing is copied here."""

    optimize_memory_usage = False

    def __init__(self) -> None:
        self.rows: list[tuple[Any, ...]] = []

    def add(self, obs: Any, next_obs: Any, action: Any, reward: Any, done: Any, infos: Any) -> None:
        self.rows.append((obs, next_obs, action, reward, done, infos))


def _worker(conn: Any, cfg_json: dict[str, Any], obs_rms: Any, num_timesteps: int, learning_starts: int) -> None:
    """The collector process: an ordinary model of the config, whose ``collect_rollouts`` runs on request."""
    try:
        import torch

        torch.set_num_threads(1)
        from efold_lib.training.build import build_model, make_vec_env
        from efold_lib.training.config import TrainConfig

        cfg = TrainConfig.from_json(cfg_json)
        # the worker never trains: no compiled learner, and a buffer it never fills (the recorder takes the adds)
        wcfg = dataclasses.replace(cfg, compile=False, precision="fp32", collector="inline", buffer_size=10_000)
        venv = make_vec_env(wcfg)
        model = build_model(wcfg, venv)
        if obs_rms is not None:
            venv.obs_rms = obs_rms
        # the env's first reset: its observation is already in the learner's statistics (the learner's own reset
        # drew the same one, from the same seed), so it is not counted twice
        venv.training = False
        _, callback = model._setup_learn(total_timesteps=2**62, callback=None, reset_num_timesteps=True)
        venv.training = True
        model.num_timesteps = int(num_timesteps)
        model.learning_starts = int(learning_starts)
        conn.send(("ready", None))
        while True:
            w0 = time.perf_counter()
            msg = conn.recv()
            idle_s = time.perf_counter() - w0  # waiting for the learner's request
            if msg is None:
                break
            weights, num_timesteps, learning_starts = msg
            with torch.no_grad():
                model.actor.load_state_dict({k: torch.from_numpy(v) for k, v in weights.items()})
            model.invalidate_numpy_actor()
            model.num_timesteps, model.learning_starts = int(num_timesteps), int(learning_starts)
            rec = _Recorder()
            c0 = time.process_time()
            out = model.collect_rollouts(
                model.env,
                callback=callback,
                train_freq=model.train_freq,
                replay_buffer=rec,  # type: ignore[arg-type]
                action_noise=model.action_noise,
                learning_starts=model.learning_starts,
                log_interval=None,
            )
            conn.send(
                (
                    "cycle",
                    {
                        "adds": rec.rows,
                        "steps": int(out.episode_timesteps),
                        "episodes": int(out.n_episodes),
                        "obs_rms": venv.obs_rms,
                        "cpu_s": time.process_time() - c0,
                        "idle_s": idle_s,
                    },
                )
            )
    except (EOFError, KeyboardInterrupt, BrokenPipeError):
        return
    except Exception as exc:  # noqa: BLE001 -- reported to the learner, which raises it
        import traceback

        try:
            conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=4)}"))
        except (OSError, BrokenPipeError):
            pass


class RolloutCollector:
    """A worker process that collects the model's cycles one ahead; see the module docstring.

    ``model`` is the learner (an :class:`~efold_lib.training.extensions.EfoldDDPG` on one environment), ``cfg`` its
    :class:`~efold_lib.training.config.TrainConfig`. :meth:`take` returns the next cycle (starting it first if none
    is in flight) and :meth:`prefetch` starts the one after with the learner's current actor."""

    def __init__(self, model: Any, cfg: Any, max_restarts: int = 3, start_timeout_s: float = 300.0) -> None:
        self.model = model
        self.cfg_json = cfg.to_json()
        self.max_restarts = int(max_restarts)
        self.start_timeout_s = float(start_timeout_s)
        self.restarts = 0
        self.worker_cpu_s = 0.0
        """Core-seconds the worker spent collecting (summed over the cycles taken)."""
        self.worker_idle_s = 0.0
        """Seconds the worker waited for the learner's next request (the learner bounds the pipeline)."""
        self.learner_wait_s = 0.0
        """Seconds the learner waited in :meth:`take` for a cycle (the collector bounds the pipeline)."""
        self._proc: Any = None
        self._conn: Any = None
        self._in_flight = False

    # -- the worker's life ------------------------------------------------------------------------------------
    def _start(self) -> None:
        ctx = get_context("spawn")
        here, there = ctx.Pipe()
        venv = self.model._vec_normalize_env
        stats = copy.deepcopy(venv.obs_rms) if venv is not None else None
        self._proc = ctx.Process(
            target=_worker,
            args=(there, self.cfg_json, stats, int(self.model.num_timesteps), int(self.model.learning_starts)),
            daemon=True,
            name="efold-collector",
        )
        self._proc.start()
        there.close()
        self._conn = here
        self._in_flight = False
        kind, payload = self._recv(self.start_timeout_s)
        if kind != "ready":
            raise CollectorError(f"the collector did not start: {payload}")

    def _recv(self, timeout_s: float | None = None) -> tuple[str, Any]:
        if timeout_s is not None and not self._conn.poll(timeout_s):
            raise EOFError("the collector did not answer")
        kind, payload = self._conn.recv()
        if kind == "error":
            raise CollectorError(f"the collector failed: {payload}")
        return kind, payload

    def _weights(self) -> dict[str, np.ndarray]:
        return {k: v.detach().cpu().numpy().copy() for k, v in self.model.actor.state_dict().items()}

    def _send_request(self) -> None:
        self._conn.send((self._weights(), int(self.model.num_timesteps), int(self.model.learning_starts)))
        self._in_flight = True

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.send(None)
            except (OSError, BrokenPipeError):
                pass
            self._conn.close()
        if self._proc is not None:
            self._proc.join(timeout=10)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(timeout=10)
        self._proc = self._conn = None
        self._in_flight = False

    # -- cycles -------------------------------------------------------------------------------------------------
    def take(self) -> dict[str, Any]:
        """The next cycle: ``{"adds", "steps", "episodes", "obs_rms", "cpu_s", "idle_s"}``. A worker that died is
        replaced and the cycle collected again (with the learner's current actor, normaliser and counters)."""
        deaths = 0
        while True:
            try:
                if self._proc is None:
                    self._start()
                if not self._in_flight:
                    self._send_request()
                w0 = time.perf_counter()
                _, cycle = self._recv()
                self.learner_wait_s += time.perf_counter() - w0
                self._in_flight = False
                self.worker_cpu_s += float(cycle["cpu_s"])
                self.worker_idle_s += float(cycle["idle_s"])
                return cycle
            except (EOFError, BrokenPipeError, ConnectionResetError, OSError) as exc:
                deaths += 1
                self.restarts += 1
                code = None if self._proc is None else self._proc.exitcode
                self.close()
                if deaths > self.max_restarts:
                    raise CollectorError(
                        f"the collector process died {deaths} times in a row (last exit code {code})"
                    ) from exc
                print(f"note: the rollout collector died (exit code {code}); starting a new one for this cycle")

    def prefetch(self) -> None:
        """Start the next cycle with the learner's current actor (a no-op while one is in flight)."""
        if self._proc is None or self._in_flight:
            return
        try:
            self._send_request()
        except (BrokenPipeError, OSError):
            code = self._proc.exitcode
            self.restarts += 1
            self.close()  # :meth:`take` starts a new worker
            print(f"note: the rollout collector died (exit code {code}); starting a new one for the next cycle")
