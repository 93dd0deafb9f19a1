"""Many candidates rolled out at once in MuJoCo's C rollout (``mujoco.rollout``) instead of one
Python ``env.step`` at a time: what a visual-MPC plan does G times from one saved state.

MetaWorld's step (``set_xyz_action`` + ``do_simulation``) is open loop in its inputs: the mocap
target moves by ``action[:3] * action_scale``, clipped to the mocap box, whatever the arm does;
the gripper's two controls are ``(a, -a)``; the mocap quaternion is set to ``(1, 0, 1, 0)``. So
the inputs of every physics step of every candidate are computed in NumPy first (the same
operations in the same order as MetaWorld's, so the same bits), and all physics steps of all
candidates run in one C call with the GIL released, on ``threads`` threads. ``env.step`` keeps
the constraint solver's warm start across its per-frame ``mj_forward``, so its frames are one
uninterrupted simulation as well: the rolled-out states, frames and outcomes equal the serial
rollout's (``vmpc.rollout`` over ``env.step``) bit for bit (``tests_sim/test_batch_rollout.py``).
Only the frames the reward model looks at are then set, completed by ``mj_forward`` and
rendered, and the end state scored.

The cup tasks' criteria read quantities accumulated after every MetaWorld step (whether the
robot touched the cup, the cup's largest displacement) and every frame (the gripper's closest
approach), which the C rollout does not report. They are recomputed from the rolled-out
states: the displacement from each step's end state; the contacts by collision detection at
the state each step's last physics step started from, with that step's inputs (the contacts
``mj_step`` leaves, which the serial path reads); the distance at each frame's end.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
import numpy.typing as npt
from mujoco import rollout as mj_rollout

from adapt2reward_sim.metaworld.tasks import EpisodeTrack

if TYPE_CHECKING:
    from adapt2reward_sim.metaworld.env import MetaWorldTaskEnv, SimState

_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS
# What MetaWorld's step sets before its physics steps: the gripper's controls and the mocap
# target's position and quaternion.
_INPUTS = int(
    mujoco.mjtState.mjSTATE_CTRL
    | mujoco.mjtState.mjSTATE_MOCAP_POS
    | mujoco.mjtState.mjSTATE_MOCAP_QUAT
)
_MOCAP_QUAT = (1.0, 0.0, 1.0, 0.0)

Outcome = tuple[npt.NDArray[np.uint8], float, bool]
"""A candidate's rendered frames (T, H, W, 3), oracle score and success."""


class BatchRollout:
    """The C rollout of one :class:`~adapt2reward_sim.metaworld.env.MetaWorldTaskEnv`."""

    def __init__(self, env: MetaWorldTaskEnv, threads: int = 1) -> None:
        if threads < 1:
            raise ValueError(f"threads must be at least 1, got {threads}")
        self._env = env
        self.threads = threads
        m = env.model
        if m.nu != 2 or m.nmocap != 1:
            raise ValueError(
                "expected MetaWorld's 2 gripper controls and 1 mocap body, "
                f"got {m.nu} and {m.nmocap}"
            )
        # nthread 0: the calling thread (no pool to hand one thread's work to).
        self._pool = mj_rollout.Rollout(nthread=threads if threads > 1 else 0)
        self._datas = [mujoco.MjData(m) for _ in range(threads)]
        self._nfull = mujoco.mj_stateSize(m, _FULL)
        self._ninputs = mujoco.mj_stateSize(m, _INPUTS)
        self._qpos_offset = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_TIME)
        # Rollouts processed (a count the tests read).
        self.candidates = 0

    def inputs(self, actions: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Every physics step's inputs (mjSTATE_CTRL | MOCAP_POS | MOCAP_QUAT) for candidates
        ``actions`` (G, frames, steps, 4) from the env's current mocap target: (G, frames ·
        steps · steps_per_frame · frame_skip, 9)."""
        env, mw = self._env, self._env.metaworld_env
        g = actions.shape[0]
        # As env.step: float32 rounding and clipping, then steps_per_frame MetaWorld steps each.
        a = np.clip(actions.astype(np.float32).reshape(g, -1, 4), -1.0, 1.0).astype(np.float64)
        a = np.repeat(a, env.steps_per_frame, axis=1)
        out = np.empty((g, a.shape[1], self._ninputs))
        out[..., 0] = a[..., 3]
        out[..., 1] = -a[..., 3]
        out[..., 5:9] = _MOCAP_QUAT
        pos = np.repeat(np.array(env.data.mocap_pos[0], dtype=np.float64)[None], g, axis=0)
        lo, hi, scale = mw.mocap_low, mw.mocap_high, mw.action_scale
        for k in range(a.shape[1]):
            # set_xyz_action: clip, scale, add, clip to the mocap box (sequential: each step
            # starts from the last one's clipped target).
            pos = np.clip(pos + np.clip(a[:, k, :3], -1, 1) * scale, lo, hi)
            out[:, k, 2:5] = pos
        return np.repeat(out, mw.frame_skip, axis=1)

    def run(
        self,
        state: SimState,
        actions: npt.NDArray[np.float64],
        frame_ids: Sequence[int],
        timing: Any = None,
    ) -> list[Outcome]:
        """Roll candidates ``actions`` (G, frames, steps, 4; as ``vmpc.rollout``'s, each step one
        ``env.step``) out from ``state``, render ``frame_ids`` of each (indices of the frames
        after which to render, as ``vmpc.rollout``) and score the end. ``timing`` (a
        ``vmpc.Timing``) gets the simulation and rendering seconds. The env is back at
        ``state`` afterwards."""
        env, m, d = self._env, self._env.model, self._env.data
        if actions.ndim != 4 or actions.shape[-1] != 4:
            raise ValueError(f"actions must be (G, frames, steps, 4), got {actions.shape}")
        g, frames = actions.shape[:2]
        if state.frame + frames > env.frames_per_episode:
            raise RuntimeError(
                f"the episode is over after {env.frames_per_episode} frames: "
                f"{frames} from frame {state.frame} do not fit"
            )
        if any(not 0 <= f < frames for f in frame_ids):
            raise ValueError(f"frame ids {list(frame_ids)} outside 0..{frames - 1}")
        t0 = time.perf_counter()
        env.restore_state(state)
        x0 = np.empty(self._nfull)
        mujoco.mj_getState(m, d, x0, _FULL)
        warm = np.array(d.qacc_warmstart, dtype=np.float64)
        inputs = self.inputs(actions)
        per_frame = inputs.shape[1] // frames
        states, _ = self._pool.rollout(
            m, self._datas, x0[None], inputs, control_spec=_INPUTS, initial_warmstart=warm[None]
        )
        cup = env.tracks_every_step
        rendering = 0.0
        out: list[Outcome] = []
        for c in range(g):
            track = state.track.copy()
            if cup:
                self._track_cup(state, track, x0, states[c], inputs[c], per_frame)
            views = []
            if frame_ids:
                t1 = time.perf_counter()
                for f in frame_ids:
                    i = (f + 1) * per_frame - 1
                    self._set(states[c, i], inputs[c, i])
                    views.append(env.render())
                rendering += time.perf_counter() - t1
            self._set(states[c, -1], inputs[c, -1])
            env._track = track
            video = np.stack(views) if views else np.zeros((0, 1, 1, 3), dtype=np.uint8)
            out.append((video, env.oracle_score(), env.success()))
        env.restore_state(state)
        self.candidates += g
        if timing is not None:
            timing.simulation += time.perf_counter() - t0 - rendering
            timing.rendering += rendering
        return out

    def _track_cup(
        self,
        state: SimState,
        track: EpisodeTrack,
        x0: npt.NDArray[np.float64],
        states: npt.NDArray[np.float64],
        inputs: npt.NDArray[np.float64],
        per_frame: int,
    ) -> None:
        """Updates a cup task's ``track`` with one candidate's ``states`` (physics steps,
        nstate), rolled out from ``x0`` with ``inputs``, as ``env.step`` accumulates it after
        every MetaWorld step and frame."""
        if state.cup_start is None:
            return  # as env.step: nothing is tracked before the episode's start is known
        env, m, d = self._env, self._env.model, self._env.data
        fs = env.metaworld_env.frame_skip
        ends = np.arange(fs - 1, states.shape[0], fs)
        # The cup's free joint's x, y in the state vector (after the time).
        adr = self._qpos_offset + env.cup_qpos_address
        xy = states[ends, adr : adr + 2]
        disp = np.hypot(xy[:, 0] - state.cup_start[0], xy[:, 1] - state.cup_start[1])
        track.max_cup_displacement = max(track.max_cup_displacement, float(disp.max()))
        if not track.touched_cup:
            for end in ends:
                # The contacts mj_step left after the step's last physics step: those of the
                # state it started from, with the step's inputs.
                self._load(states[end - 1] if end > 0 else x0, inputs[end])
                mujoco.mj_kinematics(m, d)
                mujoco.mj_collision(m, d)
                if env.touching_cup():
                    track.touched_cup = True
                    break
        for i in range(per_frame - 1, states.shape[0], per_frame):
            # The closest approach, measured after each frame.
            self._load(states[i], inputs[i])
            mujoco.mj_kinematics(m, d)
            track.min_gripper_cup_distance = min(
                track.min_gripper_cup_distance, env.gripper_cup_distance()
            )

    def _load(self, physics: npt.NDArray[np.float64], inputs: npt.NDArray[np.float64]) -> None:
        """The env's data at a rolled-out state and its step's inputs (nothing derived yet)."""
        m, d = self._env.model, self._env.data
        mujoco.mj_setState(m, d, physics, _FULL)
        mujoco.mj_setState(m, d, inputs, _INPUTS)

    def _set(self, physics: npt.NDArray[np.float64], inputs: npt.NDArray[np.float64]) -> None:
        """The env's data at a rolled-out state, positions and everything derived computed."""
        self._load(physics, inputs)
        mujoco.mj_forward(self._env.model, self._env.data)

    def close(self) -> None:
        self._pool.close()
