"""Natively vectorised ``esor_gym/ACC-v0`` and ``esor_gym/Segway-v0``: N plants per numpy call.

``gym.make_vec("esor_gym/ACC-v0", num_envs=N, vectorization_mode="vector_entry_point", **kw)``
builds an :class:`ACCVectorEnv` (likewise :class:`SegwayVectorEnv`): N copies of the single
environment with the same keyword arguments, stepped together. The truth is integrated by the
single environment's RK4 (:func:`esor_gym.integrate.rk4`) on the columns of the ``(N, n)`` state,
through the same plant right-hand side (``rhs_function(batched=True)``: numpy's ``sin`` instead of
``math.sin``), and terminated, truncated and charged by the single environment's rule
(:meth:`esor_gym.envs._base.PlantEnv.outcome`), so dynamics and episode ends have one source.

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

from collections.abc import Callable, Sequence
from typing import Any, ClassVar, Generic, TypeVar, cast

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from esor_gym.disturbances import Disturbance
from esor_gym.envs._base import OBS_LIMIT, PlantEnv, truncated_normal
from esor_gym.envs.acc import ACCEnv
from esor_gym.envs.segway import SegwayEnv
from esor_gym.integrate import rk4

__all__ = ["ACCVectorEnv", "SegwayVectorEnv", "SignalBank", "step_values"]

FloatArray = NDArray[np.float64]

#: The single env a vector env is made of (its prototype's type).
EnvT = TypeVar("EnvT", bound=PlantEnv)


def step_values(info: dict[str, Any], key: str) -> NDArray[Any]:
    """``info[key]`` of the step just taken, one row per sub-env, the finished ones included.

    With ``AutoresetMode.SAME_STEP`` the info row of a sub-env that terminated or was truncated
    already belongs to its next episode (its reset); the finished episode's last values are in
    ``info["final_info"]``. Reading ``info["h"]`` alone therefore misses exactly the step that
    ended an episode, a collision for one. This takes those rows from ``final_info``, and works
    when every sub-env finished at once (gymnasium's vector envs then hold only reset infos).
    Raises ``KeyError`` if neither holds ``key``.
    """
    final = info.get("final_info")
    if not final or key not in final:
        return np.asarray(info[key])
    last = np.asarray(final[key])
    mask = final.get("_" + key, info.get("_final_info", info.get("_final_obs")))
    if mask is None:
        raise KeyError(
            f"info['final_info'] holds {key!r} but no mask says which sub-envs finished "
            f"('_{key}', '_final_info' or '_final_obs')"
        )
    mask = np.asarray(mask, dtype=bool)
    if key not in info:  # every row finished: the reset infos lack the key
        return last.copy()
    out = np.array(info[key])
    out[mask] = last[mask]
    return out


class SignalBank:
    """The disturbance signals of N sub-environments, one per slot, evaluated on arrays.

    Each signal says how it is evaluated over columns (:meth:`Disturbance.columns`: a formula
    written next to its ``value``, and its parameters); the slots that share a formula are
    evaluated in one numpy call on their parameter columns. A signal without one (a
    user-defined family) is evaluated with its own ``value`` per slot, a slow path (a Python
    loop over those slots) kept so that such families still work.
    """

    def __init__(self, n: int) -> None:
        self.n = n
        self.signals: list[Disturbance | None] = [None] * n
        self._forms: list[tuple[Callable[..., Any], tuple[float, ...]] | None] = [None] * n
        # (formula, slots or None for all, parameter columns, buffer) per formula
        self._groups: list[
            tuple[Callable[..., Any], NDArray[np.intp] | None, FloatArray, FloatArray]
        ] = []
        self._other: list[int] = []
        self._where: dict[int, tuple[int, int]] = {}  # slot -> (group, column)

    def set(self, i: int, signal: Disturbance) -> None:
        """Store ``signal`` in slot ``i``."""
        self.signals[i] = signal
        form = signal.columns()
        old = self._forms[i]
        self._forms[i] = form
        where = self._where.get(i)
        if where is not None and form is not None and old is not None and form[0] is old[0]:
            g, pos = where  # the same formula (a new draw of the family): new parameters only
            self._groups[g][2][:, pos] = form[1]
        elif all(s is not None for s in self.signals):
            self._regroup()

    def _regroup(self) -> None:
        by_formula: dict[Callable[..., Any], list[int]] = {}
        self._other = []
        for i, form in enumerate(self._forms):
            if form is None:
                self._other.append(i)
            else:
                by_formula.setdefault(form[0], []).append(i)
        self._groups, self._where = [], {}
        for g, (formula, slots) in enumerate(by_formula.items()):
            params = np.array([self._forms[i][1] for i in slots], dtype=np.float64).T  # type: ignore[index]
            idx = None if len(slots) == self.n else np.array(slots, dtype=np.intp)
            self._groups.append((formula, idx, params, np.empty(len(slots))))
            self._where.update((i, (g, pos)) for pos, i in enumerate(slots))

    def value(self, t: FloatArray, out: FloatArray) -> FloatArray:
        """Write ``d_i(t_i)`` of every slot into ``out`` (shape (N,)) and return it."""
        for formula, idx, params, buf in self._groups:
            if idx is None:
                formula(t, *params, out=out)
            else:
                out[idx] = formula(t[idx], *params, out=buf)
        signals = self.signals
        for i in self._other:
            out[i] = signals[i].value(float(t[i]))  # type: ignore[union-attr]
        return out


class _PlantVectorEnv(VectorEnv, Generic[EnvT]):
    """Shared machinery: seeding, autoreset, action checks, observation and info buffers."""

    metadata: dict[str, Any] = {  # noqa: RUF012
        "autoreset_mode": AutoresetMode.SAME_STEP,
        "render_modes": [],
    }
    _single_cls: ClassVar[type[PlantEnv]]
    prototype: EnvT
    n_state: ClassVar[int]
    #: Columns of ``info["disturbance"]`` that hold the signal sample ``d`` of the plant's
    #: right-hand side (ACC: ``(d0, v_l)``; Segway: ``(d1, d2)``).
    _signal_columns: ClassVar[tuple[int, ...]]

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
        self.prototype = cast(EnvT, self._single_cls(**env_kwargs))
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
        self._x[:] = self.prototype.initial_state
        self._k = np.zeros(N, dtype=np.int64)
        self._t = np.zeros(N)
        self._a = np.zeros(N)
        self._u = np.zeros(N)
        self._reward = np.zeros(N)
        self._terminated = np.zeros(N, dtype=bool)
        self._truncated = np.zeros(N, dtype=bool)
        shape = self.single_observation_space.shape
        assert shape is not None  # a Box of outputs
        n_obs = shape[0]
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
        self.model = self.prototype.model
        self.true_model = self.prototype.true_model
        self.disturbance_bounds = self.prototype.disturbance_bounds
        self._rhs = self.true_model.rhs_function(batched=True)
        self._rhs_unread = self.true_model.rhs_unread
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
        self._write_outputs()
        self._write_reward(a)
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
            self._sample(i, rng)
            # The start after the signals, in the single environment's draw order.
            self._x[i] = self.prototype.draw_start(rng) if x0 is None else x0[i]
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

    def _integrate(self, u: FloatArray) -> None:
        """One control period of every sub-env, ``u`` held: the single env's RK4 on columns,
        started from the disturbance row of the last info (``d(t)`` at the same times)."""
        env = self.prototype
        d_now = tuple(self._d[:, j] for j in self._signal_columns)
        args = (self._t, env.dt, env.n_substeps, d_now)
        x = rk4(self._rhs, self._columns(), u, self._signal, *args, unread=self._rhs_unread)
        for j, column in enumerate(x):
            self._x[:, j] = column

    def _columns(self) -> tuple[FloatArray, ...]:
        """The state's columns, as views of the ``(N, n)`` buffer (made per call: views kept as
        attributes would turn into detached copies when the env is pickled)."""
        return tuple(self._x.T)

    def _write_outputs(self, idx: NDArray[np.intp] | None = None) -> None:
        """Time, the termination rule's flags, true outputs and info rows of every sub-env;
        observations of rows ``idx``.

        The flags (``terminated``, ``truncated``, ``h``, ``cost``) come from the single env's
        :meth:`PlantEnv.outcome` at every call; only those of a step are returned, the ones
        evaluated at a reset are overwritten by the next step.
        """
        np.multiply(self._k, self.dt, out=self._t)  # t = k dt, as the single env computes it
        h, cost, terminated, truncated = self.prototype.outcome(
            self._columns(), self._k, self.max_episode_steps
        )
        self._h[...] = h
        self._cost[...] = cost
        self._terminated[...] = terminated
        self._truncated[...] = truncated
        self._write_plant_outputs()
        self._finish_obs(idx)

    # -- per plant ---------------------------------------------------------------------------
    def _sample(self, i: int, rng: np.random.Generator) -> None:
        raise NotImplementedError

    def _signal(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The disturbance sample ``d`` of every sub-env at times ``t`` (new arrays per call)."""
        raise NotImplementedError

    def _write_reward(self, a: FloatArray) -> None:
        raise NotImplementedError

    def _write_plant_outputs(self) -> None:
        raise NotImplementedError


class ACCVectorEnv(_PlantVectorEnv[ACCEnv]):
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
    _signal_columns = (0, 1)

    def _setup(self, num_envs: int) -> None:
        env = self.prototype
        self.lead_speed_measured = env.lead_speed_measured
        self._d0 = SignalBank(num_envs)
        self._vl = SignalBank(num_envs)

    def _sample(self, i: int, rng: np.random.Generator) -> None:
        env = self.prototype
        self._d0.set(i, env.d0_family.sample(rng))  # same draw order as ACCEnv.reset
        self._vl.set(i, env.lead_family.sample(rng))

    def _signal(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        n = self.num_envs
        return self._d0.value(t, np.empty(n)), self._vl.value(t, np.empty(n))

    def _write_reward(self, a: FloatArray) -> None:
        env = self.prototype
        self._reward[...] = env.reward(self._x[:, 0], a, self._terminated)

    def _write_plant_outputs(self) -> None:
        self._d0.value(self._t, self._d[:, 0])
        self._vl.value(self._t, self._d[:, 1])
        self._y[:, :2] = self._x
        if self.lead_speed_measured:
            self._y[:, 2] = self._d[:, 1]


class SegwayVectorEnv(_PlantVectorEnv[SegwayEnv]):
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
    _signal_columns = (2, 3)

    def _setup(self, num_envs: int) -> None:
        self._d1 = SignalBank(num_envs)
        self._d2 = SignalBank(num_envs)

    def _sample(self, i: int, rng: np.random.Generator) -> None:
        env = self.prototype
        d1, d2 = env.disturbance_pair.sample(rng)  # same draw order as SegwayEnv.reset
        self._d1.set(i, d1)
        self._d2.set(i, d2)

    def _signal(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        n = self.num_envs
        return self._d1.value(t, np.empty(n)), self._d2.value(t, np.empty(n))

    def _write_reward(self, a: FloatArray) -> None:
        env = self.prototype
        self._reward[...] = env.reward(self._x[:, 0], self._x[:, 1], a, self._terminated)

    def _write_plant_outputs(self) -> None:
        self._d1.value(self._t, self._d[:, 2])
        self._d2.value(self._t, self._d[:, 3])
        self._y[...] = self._x[:, :2]
