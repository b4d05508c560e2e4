"""Natively vectorised ``esor_gym/ACC-v0`` and ``esor_gym/Segway-v0``: N plants per numpy call.

``gym.make_vec("esor_gym/ACC-v0", num_envs=N, vectorization_mode="vector_entry_point", **kw)``
builds an :class:`ACCVectorEnv` (likewise :class:`SegwayVectorEnv`): N copies of the single
environment with the same keyword arguments, stepped together. The truth is integrated with the
same fixed-step RK4 scheme as the single environment, on arrays, through the same plant methods
(``ACCModel.rhs``, ``SegwayModel._fg``), so the dynamics have one source.

Autoreset: ``AutoresetMode.SAME_STEP`` (SB3's convention). On a step where sub-env i terminates
or is truncated, the returned observation and info rows of i already belong to its next episode;
the last observation of the finished episode is in ``info["final_obs"][i]`` and its info in
``info["final_info"]`` (arrays with masks ``info["final_info"]["_h"]`` etc.), with
``info["_final_obs"]`` the mask of the sub-envs that finished.

Seeding (the same mapping as ``gymnasium.vector.SyncVectorEnv``): ``reset(seed=s)`` seeds
sub-env i with ``s + i``; ``reset(seed=[s_0, ..., s_{N-1}])`` with ``s_i``; each sub-env owns a
generator created exactly as ``gym.Env.reset(seed=s_i)`` creates ``np_random``, and draws its
disturbance signals from it in the same order as the single environment. Sub-env i with seed
``s_i`` therefore reproduces ``gym.make(id, **kw).reset(seed=s_i)`` and, across autoresets,
the single environment's later ``reset()`` calls without a seed (tested to 1e-9 relative).
Measurement noise is the exception: it is drawn in one call per step from the vector
environment's own ``np_random`` (seeded with ``s``), so it has the single environment's
distribution (Gaussian truncated at ``noise_bound``) but not its sequence.

Infos are dicts of arrays, one row per sub-env: ``state`` (N, n), ``disturbance`` (N, n),
``h`` (N,), ``cost`` (N,), ``t`` (N,) [s], ``u`` (N,) [physical units], each with its
all-true ``_key`` mask (gymnasium's vector-info convention).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from esor_gym.disturbances import ConstantSignal, Disturbance, Sinusoid, StopAndGo
from esor_gym.envs._base import OBS_LIMIT, PlantEnv, truncated_normal
from esor_gym.envs.acc import ACCEnv
from esor_gym.envs.segway import FALL_PITCH, SegwayEnv
from esor_gym.plants.acc import rk4_substep as acc_rk4_substep
from esor_gym.plants.segway import rk4_substep as segway_rk4_substep

__all__ = ["ACCVectorEnv", "SegwayVectorEnv", "SignalBank"]

FloatArray = NDArray[np.float64]

_KIND_SINE = 0  # ConstantSignal and Sinusoid: offset + amplitude sin(omega t + phase)
_KIND_STOP_AND_GO = 1
_KIND_OTHER = 2  # any other Disturbance: evaluated per slot with its own value()


class SignalBank:
    """The disturbance signals of N sub-environments, one per slot, evaluated on arrays.

    Constant, sinusoidal and stop-and-go signals (every named family) are stored as parameter
    arrays and evaluated with the same arithmetic as their ``value`` methods, in numpy. A signal
    of another type is evaluated with its own ``value`` per slot, a slow path (a Python loop
    over those slots) kept so that user-defined families still work.
    """

    def __init__(self, n: int) -> None:
        self.n = n
        self.kind = np.zeros(n, dtype=np.int8)
        # Sinusoid parameters (a constant c is offset c, amplitude 0).
        self.offset = np.zeros(n)
        self.amplitude = np.zeros(n)
        self.omega = np.zeros(n)
        self.phase = np.zeros(n)
        # Stop-and-go parameters, see esor_gym.disturbances.StopAndGo.
        self._sg = np.zeros((9, n))
        self.signals: list[Disturbance | None] = [None] * n
        self._sg_idx = np.zeros(0, dtype=np.intp)
        self._other_idx = np.zeros(0, dtype=np.intp)
        self._constant = True

    def set(self, i: int, signal: Disturbance) -> None:
        """Store ``signal`` in slot ``i``."""
        self.signals[i] = signal
        self.offset[i] = self.amplitude[i] = self.omega[i] = self.phase[i] = 0.0
        t = type(signal)
        if t is ConstantSignal:
            self.kind[i] = _KIND_SINE
            self.offset[i] = signal.c  # type: ignore[attr-defined]
        elif t is Sinusoid:
            self.kind[i] = _KIND_SINE
            s: Sinusoid = signal  # type: ignore[assignment]
            self.offset[i], self.amplitude[i] = s.offset, s.amplitude
            self.omega[i], self.phase[i] = s._omega, s.phase
        elif t is StopAndGo:
            self.kind[i] = _KIND_STOP_AND_GO
            g: StopAndGo = signal  # type: ignore[assignment]
            self._sg[:, i] = (
                g.v_high,
                g.v_low,
                g._dv,
                g._t_ramp,
                g._t1,
                g._t2,
                g._t3,
                g.period,
                g.t_offset,
            )
        else:
            self.kind[i] = _KIND_OTHER
        self._sg_idx = np.flatnonzero(self.kind == _KIND_STOP_AND_GO)
        self._other_idx = np.flatnonzero(self.kind == _KIND_OTHER)
        # Constant signals everywhere (e.g. the paper's lead speed): no sine to evaluate.
        self._constant = bool(
            not self._sg_idx.size and not self._other_idx.size and not self.amplitude.any()
        )

    def value(self, t: FloatArray, out: FloatArray) -> FloatArray:
        """Write ``d_i(t_i)`` of every slot into ``out`` (shape (N,)) and return it."""
        if self._constant:
            out[...] = self.offset
            return out
        np.multiply(self.omega, t, out=out)
        out += self.phase
        np.sin(out, out=out)
        out *= self.amplitude
        out += self.offset
        if self._sg_idx.size:
            out[self._sg_idx] = self._stop_and_go(t[self._sg_idx], self._sg[:, self._sg_idx])
        for i in self._other_idx.tolist():
            out[i] = self.signals[i].value(float(t[i]))  # type: ignore[union-attr]
        return out

    @staticmethod
    def _stop_and_go(t: FloatArray, p: FloatArray) -> FloatArray:
        """``StopAndGo.value`` on arrays (same segments and ramp formula)."""
        v_high, v_low, dv, t_ramp, t1, t2, t3, period, t_off = p
        s = np.mod(t + t_off, period)
        into = np.where(s < t2, s - t1, s - t3)  # time into the current ramp (if on one)
        with np.errstate(divide="ignore", invalid="ignore"):
            ramp = 0.5 * dv * (1.0 - np.cos(np.pi * into / t_ramp))
        return np.where(
            s < t1, v_high, np.where(s < t2, v_high - ramp, np.where(s < t3, v_low, v_low + ramp))
        )


class _PlantVectorEnv(VectorEnv):
    """Shared machinery: seeding, autoreset, action checks, observation and info buffers."""

    metadata: ClassVar[dict[str, Any]] = {
        "autoreset_mode": AutoresetMode.SAME_STEP,
        "render_modes": [],
    }
    _single_cls: ClassVar[type[PlantEnv]]
    n_state: ClassVar[int]

    def __init__(
        self,
        num_envs: int = 1,
        *,
        max_episode_steps: int | None = None,
        copy: bool = True,
        render_mode: str | None = None,
        **env_kwargs: Any,
    ) -> None:
        if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if render_mode is not None:
            raise ValueError("the vectorised esor_gym envs do not render; use render_mode=None")
        if max_episode_steps is not None and (
            not isinstance(max_episode_steps, int) or max_episode_steps < 1
        ):
            raise ValueError(
                f"max_episode_steps must be a positive int or None, got {max_episode_steps!r}"
            )
        # The single environment validates the arguments and holds the models, families and
        # time grid: one source for every setting. It is never stepped.
        self.prototype: PlantEnv = self._single_cls(**env_kwargs)
        if max_episode_steps is None:  # the env's time limit (max_episode_seconds)
            max_episode_steps = self.prototype.max_episode_steps
        self.env_kwargs = dict(env_kwargs)
        self.num_envs = num_envs
        self.max_episode_steps = max_episode_steps
        self.copy = bool(copy)
        self.render_mode = None
        self.dt = self.prototype.dt
        self.u_max = self.prototype.u_max
        self.single_observation_space = self.prototype.observation_space
        self.single_action_space = self.prototype.action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        N, n = num_envs, self.n_state
        self._rngs: list[np.random.Generator | None] = [None] * N
        self._x = np.empty((N, n))
        self._x[:] = self.prototype.initial_state  # type: ignore[attr-defined]
        self._k = np.zeros(N, dtype=np.int64)
        self._t = np.zeros(N)
        self._a = np.zeros(N)
        self._u = np.zeros(N)
        self._reward = np.zeros(N)
        self._terminated = np.zeros(N, dtype=bool)
        self._truncated = np.zeros(N, dtype=bool)
        n_obs = self.single_observation_space.shape[0]
        self._y = np.empty((N, n_obs))
        self._obs = np.empty((N, n_obs), dtype=np.float32)
        self._d = np.zeros((N, n))
        self._h = np.empty(N)
        self._cost = np.empty(N)
        self._true_mask = np.ones(N, dtype=bool)
        self._true_mask.flags.writeable = False  # shared by every info: read-only, not copied
        self._noise_std = self.prototype.noise_std
        self._noisy = self.prototype._noisy
        self._ready = False
        self.model = self.prototype.model  # type: ignore[attr-defined]
        self.true_model = self.prototype.true_model  # type: ignore[attr-defined]
        self.disturbance_bounds = self.prototype.disturbance_bounds  # type: ignore[attr-defined]
        self._setup(num_envs)

    def _setup(self, num_envs: int) -> None:
        """Plant-specific buffers and signal banks (called at the end of ``__init__``)."""
        raise NotImplementedError

    # -- Gymnasium vector API ----------------------------------------------------------------
    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset all sub-envs (or those in ``options["reset_mask"]``); see the module docstring.

        ``options["initial_state"]``: shape ``(n,)`` for every reset sub-env or ``(N, n)``.
        """
        N = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * N
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(N)]
            self._np_random, self._np_random_seed = seeding.np_random(int(seed))
        else:
            seeds = list(seed)
            if len(seeds) != N:
                raise ValueError(f"seed list must have num_envs={N} entries, got {len(seeds)}")
            if all(isinstance(s, (int, np.integer)) for s in seeds):
                self._np_random = np.random.default_rng([int(s) for s in seeds])  # type: ignore[arg-type]
        opts = dict(options or {})
        mask = opts.pop("reset_mask", None)
        if mask is None:
            mask = self._true_mask
        elif not (isinstance(mask, np.ndarray) and mask.dtype == np.bool_ and mask.shape == (N,)):
            raise ValueError(f"options['reset_mask'] must be a bool array of shape ({N},)")
        x0 = opts.pop("initial_state", None)
        if opts:
            raise ValueError(
                f"unknown reset options {sorted(opts)}; valid: ['initial_state', 'reset_mask']"
            )
        if x0 is not None:
            arr = np.asarray(x0, dtype=np.float64)
            n = self.n_state
            if arr.shape not in ((n,), (N, n)) or not np.all(np.isfinite(arr)):
                raise ValueError(f"initial_state must be {n} or ({N}, {n}) finite numbers")
            x0 = np.broadcast_to(arr, (N, n))
        idx = np.flatnonzero(mask)
        self._reset_rows(idx, seeds, x0)
        self._terminated[idx] = False
        self._truncated[idx] = False
        self._ready = True
        self._write_outputs(None if idx.size == N else idx)
        return self._out_obs(), self._info()

    def step(
        self, actions: Any
    ) -> tuple[
        NDArray[np.float32], FloatArray, NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]
    ]:
        """Step every sub-env with ``actions`` (shape (N, 1) or (N,), normalised to [-1, 1])."""
        if not self._ready:
            raise gym.error.ResetNeeded("call reset() before step()")
        a = self._action_to_unit(actions)
        np.multiply(a, self.u_max, out=self._u)
        self._integrate(self._u)
        self._k += 1
        self._reward_and_termination(a)
        if self.max_episode_steps is not None:
            np.greater_equal(self._k, self.max_episode_steps, out=self._truncated)
        self._write_outputs()
        done = self._terminated | self._truncated
        obs, reward = self._out_obs(), self._reward.copy()
        terminated, truncated = self._terminated.copy(), self._truncated.copy()
        if not done.any():
            return obs, reward, terminated, truncated, self._info()
        # SAME_STEP autoreset: keep the finished episodes' last outputs, then restart them.
        final_obs = np.full(self.num_envs, None, dtype=object)
        idx = np.flatnonzero(done)
        for i in idx.tolist():  # object array of per-env observations (gymnasium's format)
            final_obs[i] = obs[i].copy()
        final_info = self._info(copy=True, mask=done.copy())
        self._reset_rows(idx, [None] * self.num_envs, None)
        self._write_outputs(idx)
        info = self._info()
        info["final_obs"], info["_final_obs"] = final_obs, done
        info["final_info"], info["_final_info"] = final_info, done.copy()
        return self._out_obs(), reward, terminated, truncated, info

    # -- shared internals --------------------------------------------------------------------
    def _reset_rows(
        self, idx: NDArray[np.intp], seeds: Sequence[int | None], x0: FloatArray | None
    ) -> None:
        """Restart the sub-envs ``idx`` (a short loop: one generator per reset sub-env)."""
        for i in idx.tolist():
            if seeds[i] is not None or self._rngs[i] is None:
                self._rngs[i], _ = seeding.np_random(seeds[i])
            rng = self._rngs[i]
            self._sample(i, rng)  # type: ignore[arg-type]
            # The start after the signals, in the single environment's draw order.
            self._x[i] = self.prototype.draw_start(rng) if x0 is None else x0[i]  # type: ignore[attr-defined]
        self._k[idx] = 0
        self._u[idx] = 0.0

    def _action_to_unit(self, actions: Any) -> FloatArray:
        arr = np.asarray(actions, dtype=np.float64)
        N = self.num_envs
        if arr.shape == (N, 1):
            arr = arr[:, 0]
        if arr.shape != (N,):
            raise ValueError(f"actions must have shape ({N}, 1), got {np.shape(actions)}")
        if not np.isfinite(arr).all():
            raise ValueError("actions must be finite; the state was not changed")
        # Out-of-range actions are clipped to the actuator range, as in the single env.
        return np.clip(arr, -1.0, 1.0, out=self._a)

    def _out_obs(self) -> NDArray[np.float32]:
        return self._obs.copy() if self.copy else self._obs

    def _finish_obs(self, idx: NDArray[np.intp] | None) -> None:
        """Rows ``idx`` (all if None) of ``_y`` plus noise, clipped, into the float32 buffer.

        Noise comes from the vector env's ``np_random``; only the rows being written draw it,
        so a partial reset leaves the other sub-envs' observations as they were.
        """
        y = self._y if idx is None else self._y[idx]
        if self._noisy:
            z = truncated_normal(self.np_random, self.prototype._noise_cut, y.shape)
            y = y + self._noise_std * z
        np.clip(y, -OBS_LIMIT, OBS_LIMIT, out=y)
        if idx is None:
            self._obs[...] = y
        else:
            self._obs[idx] = y

    def _info(
        self, *, copy: bool | None = None, mask: NDArray[np.bool_] | None = None
    ) -> dict[str, Any]:
        cp = self.copy if copy is None else copy
        m = self._true_mask if mask is None else mask
        vals = {
            "state": self._x,
            "disturbance": self._d,
            "h": self._h,
            "cost": self._cost,
            "t": self._t,
            "u": self._u,
        }
        info: dict[str, Any] = {}
        for key, v in vals.items():
            info[key] = v.copy() if cp else v
            info["_" + key] = m
        return info

    def _write_outputs(self, idx: NDArray[np.intp] | None = None) -> None:
        """Time, true outputs and info rows of every sub-env; observations of rows ``idx``."""
        np.multiply(self._k, self.dt, out=self._t)  # t = k dt, as the single env computes it
        self._write_plant_outputs()
        self._finish_obs(idx)

    # -- per plant ---------------------------------------------------------------------------
    def _sample(self, i: int, rng: np.random.Generator) -> None:
        raise NotImplementedError

    def _integrate(self, u: FloatArray) -> None:
        raise NotImplementedError

    def _reward_and_termination(self, a: FloatArray) -> None:
        raise NotImplementedError

    def _write_plant_outputs(self) -> None:
        raise NotImplementedError


class ACCVectorEnv(_PlantVectorEnv):
    """N ``esor_gym/ACC-v0`` environments stepped together (see the module docstring).

    Args:
        num_envs: number of sub-environments N.
        max_episode_steps: truncation after this many steps; None: the env's
            ``max_episode_seconds`` (20 s by default; pass ``max_episode_seconds=None`` for none).
        copy: return copies of the observation and info arrays (False: internal buffers that
            the next call overwrites).
        render_mode: must be None.
        **env_kwargs: the arguments of :class:`esor_gym.envs.ACCEnv`, validated by it.
    """

    _single_cls = ACCEnv
    n_state = 2

    def _setup(self, num_envs: int) -> None:
        env: ACCEnv = self.prototype  # type: ignore[assignment]
        self.lead_speed_measured = env.lead_speed_measured
        self._d0 = SignalBank(num_envs)
        self._vl = SignalBank(num_envs)
        self._buf = {
            k: np.empty(num_envs) for k in ("ta", "tm", "tb", "da", "la", "dm", "lm", "db", "lb")
        }

    def _sample(self, i: int, rng: np.random.Generator) -> None:
        env: ACCEnv = self.prototype  # type: ignore[assignment]
        self._d0.set(i, env.d0_family.sample(rng))  # same draw order as ACCEnv.reset
        self._vl.set(i, env.lead_family.sample(rng))

    def _integrate(self, u: FloatArray) -> None:
        """RK4 as ``ACCEnv._integrate``, on arrays, through ``ACCModel.rhs`` (plain arithmetic)."""
        env = self.prototype
        rhs = self.true_model.rhs
        b = self._buf
        h = env.substep
        h2 = 0.5 * h
        v, gap = self._x[:, 0].copy(), self._x[:, 1].copy()
        t0 = self._t
        # d(t0) at t0 = k dt is the info row written after the last step (the same times).
        da, la = b["da"], b["la"]
        da[...] = self._d[:, 0]
        la[...] = self._d[:, 1]
        for i in range(env.n_substeps):  # sub-steps, not sub-envs
            t = t0 + i * h
            np.add(t, h2, out=b["tm"])
            np.add(t, h, out=b["tb"])
            dm, lm = self._d0.value(b["tm"], b["dm"]), self._vl.value(b["tm"], b["lm"])
            db, lb = self._d0.value(b["tb"], b["db"]), self._vl.value(b["tb"], b["lb"])
            v, gap = acc_rk4_substep(rhs, v, gap, u, (da, la), (dm, lm), (db, lb), h)
            da[...] = db
            la[...] = lb
        self._x[:, 0] = v
        self._x[:, 1] = gap

    def _reward_and_termination(self, a: FloatArray) -> None:
        env: ACCEnv = self.prototype  # type: ignore[assignment]
        v_f, gap = self._x[:, 0], self._x[:, 1]
        np.less_equal(gap, 0.0, out=self._terminated)
        self._reward[...] = env.reward(v_f, a, self._terminated)

    def _write_plant_outputs(self) -> None:
        self._d0.value(self._t, self._d[:, 0])
        self._vl.value(self._t, self._d[:, 1])
        self._y[:, :2] = self._x
        if self.lead_speed_measured:
            self._y[:, 2] = self._d[:, 1]
        self._h[...] = self.model.h(self._x)
        np.less(self._h, 0.0, out=self._cost, casting="unsafe")


class SegwayVectorEnv(_PlantVectorEnv):
    """N ``esor_gym/Segway-v0`` environments stepped together (see the module docstring).

    Args:
        num_envs: number of sub-environments N.
        max_episode_steps: truncation after this many steps; None: the env's
            ``max_episode_seconds`` (20 s by default; pass ``max_episode_seconds=None`` for none).
        copy: return copies of the observation and info arrays (False: internal buffers that
            the next call overwrites).
        render_mode: must be None.
        **env_kwargs: the arguments of :class:`esor_gym.envs.SegwayEnv`, validated by it.
    """

    _single_cls = SegwayEnv
    n_state = 4

    def _setup(self, num_envs: int) -> None:
        self._d1 = SignalBank(num_envs)
        self._d2 = SignalBank(num_envs)
        self._buf = {
            k: np.empty(num_envs) for k in ("tm", "tb", "ea", "fa", "em", "fm", "eb", "fb")
        }

    def _sample(self, i: int, rng: np.random.Generator) -> None:
        env: SegwayEnv = self.prototype  # type: ignore[assignment]
        d1, d2 = env.disturbance_pair.sample(rng)  # same draw order as SegwayEnv.reset
        self._d1.set(i, d1)
        self._d2.set(i, d2)

    def _rhs(
        self,
        phi: FloatArray,
        v: FloatArray,
        w: FloatArray,
        u: FloatArray,
        d1: FloatArray,
        d2: FloatArray,
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``SegwayModel.rhs`` on arrays: the same ``_fg`` with ``numpy.sin``/``cos``."""
        f_v, f_w, g_v, g_w = self.true_model._fg(np.sin(phi), np.cos(phi), v, w)
        return v, w, f_v + g_v * u + d1, f_w + g_w * u + d2

    def _integrate(self, u: FloatArray) -> None:
        """RK4 as ``SegwayEnv._integrate``, on arrays."""
        env = self.prototype
        rhs = self._rhs
        b = self._buf
        h = env.substep
        h2 = 0.5 * h
        x = self._x
        p, phi, v, w = (x[:, j].copy() for j in range(4))
        t0 = self._t
        # d(t0) at t0 = k dt is the info row written after the last step (the same times).
        ea, fa = b["ea"], b["fa"]
        ea[...] = self._d[:, 2]
        fa[...] = self._d[:, 3]
        for i in range(env.n_substeps):  # sub-steps, not sub-envs
            t = t0 + i * h
            np.add(t, h2, out=b["tm"])
            np.add(t, h, out=b["tb"])
            em, fm = self._d1.value(b["tm"], b["em"]), self._d2.value(b["tm"], b["fm"])
            eb, fb = self._d1.value(b["tb"], b["eb"]), self._d2.value(b["tb"], b["fb"])
            p, phi, v, w = segway_rk4_substep(rhs, p, phi, v, w, u, (ea, fa), (em, fm), (eb, fb), h)
            ea[...] = eb
            fa[...] = fb
        x[:, 0], x[:, 1], x[:, 2], x[:, 3] = p, phi, v, w

    def _reward_and_termination(self, a: FloatArray) -> None:
        env: SegwayEnv = self.prototype  # type: ignore[assignment]
        p, phi = self._x[:, 0], self._x[:, 1]
        np.greater_equal(np.abs(phi), FALL_PITCH, out=self._terminated)
        self._reward[...] = env.reward(p, phi, a, self._terminated)

    def _write_plant_outputs(self) -> None:
        self._d1.value(self._t, self._d[:, 2])
        self._d2.value(self._t, self._d[:, 3])
        self._y[...] = self._x[:, :2]
        self._h[...] = self.model.h(self._x)
        np.less(self._h, 0.0, out=self._cost, casting="unsafe")
