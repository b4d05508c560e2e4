"""Reproduction of the paper's ACC and Segway comparisons (Figs. 1, 2, 4, 5; SPEC section 6).

The experiments are data: a :class:`Scenario` names an environment, a reference policy and its
:class:`RunSpec` rows (shield method plus settings). :func:`run_all` runs every row with
:func:`shields.evaluation.rollout`, :func:`summary` reduces the runs to the numbers of
``summary.json``, :func:`evaluate_claims` checks each statement of the paper against them with a
criterion fixed here in advance, and :func:`report_markdown` writes them up.

Settings shared by all rows (the paper's): ESO bandwidth ``omega_c = 20`` rad/s, DOB gain
``k_b = 10`` 1/s. The paper rows (``esor``) compute the ESO bound of Lemma 1 at the estimation
sample time ``T = 1e-4`` s (``bound_T``) with the ``steady_state`` margin of the paper's remark;
the extra rows ``esor_sound`` (bound for the observer as it runs, at ``dt``) and
``esor_rigorous`` (eq_33's full margin, bound at ``dt``) show what the project's own defaults
change.

Choices the paper leaves open, made here:

* ACC reference ``u_ref = F_r(y_1)``: the wheel force that holds the measured speed against the
  rolling resistance. Every speed change then comes from the CLF row (towards ``v_d``) or the CBF
  row (the gap); ``u_ref = 0`` would make the reference a coasting car that the CLF fights.
* ACC CLF: ``clf_rate = 10`` 1/s, ``clf_weight = 1e-2`` (on the normalised input, see
  :class:`shields.core.Shield`): strong enough that the true-d run accelerates at the input
  limit from 20 m/s towards ``v_d = 24`` m/s until the gap forces it down to the lead's speed
  (Fig. 1's shape). The class-K rate is the shield default ``alpha = 0.25`` 1/s.
* Segway reference: the paper's nominal law ``k(x)`` (eq_segway2) on the true state, a
  privileged reference (the shield itself is not). The shield's viability backup is switched
  off (``viability_backup=False``) in the paper scenario, because it replaces the reference and
  so changes the experiment; ``segway_backup`` repeats the comparison with it on.
* ``tracking_rmse``: ACC, RMS of ``v_f - v_d`` [m/s], the error the CLF ``V = (v_f - v_d)^2``
  penalises; once the gap binds no method can reach ``v_d``, so the number mixes the tracking
  phase with the following phase, and a method that slows down earlier than needed scores
  worse. (How close each method stays to the true-d run is reported separately, as the RMS
  speed difference to the ``oracle`` row.) Segway, RMS of ``p - p_d`` [m].
* ``interventions``: steps on which the barrier row decided the input (the row active at the
  solution, or the QP infeasible), read from the shield's QP records. On the ACC the CLF makes
  ``u`` differ from ``u_ref`` on every step, so the shield's own ``intervened`` flag would count
  the CLF as well.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

import esor_gym  # noqa: F401  (registers the environments)
from esor_gym.disturbances import Bound
from esor_gym.plants.segway import PHI_SAFE_SQ
from shields._io import write_atomic
from shields.certificate import UncertifiedWarning
from shields.core import Shield
from shields.evaluation import Policy, Rollout, rollout
from shields.factory import make_shield

__all__ = [
    "ACC_CLF",
    "ACC_PAPER_BARRIER",
    "LEAD_ACCEL_BOUND",
    "METRICS",
    "PAPER_SETTINGS",
    "PHI_LIMIT",
    "Claim",
    "Metrics",
    "RunResult",
    "RunSpec",
    "Scenario",
    "acc_paper_bounds",
    "default_progress",
    "evaluate_claims",
    "margin_note",
    "metrics",
    "report_markdown",
    "run_all",
    "run_one",
    "scenarios",
    "summary",
    "write_atomic",
]

T = TypeVar("T")

#: Shield settings the paper states: ESO bandwidth [rad/s], DOB gain [1/s], Lemma 1 at T [s],
#: margin of the paper's remark.
PAPER_SETTINGS: dict[str, Any] = {
    "omega_c": 20.0,
    "k_b": 10.0,
    "bound_T": 1e-4,
    "margin": "steady_state",
    # The paper's settings are not certified (SPEC section 7): they run with a warning, which
    # run_one records in RunResult.certified instead of printing it.
    "certify": "warn",
    "timing": True,  # the report's mean_solve_us
}
#: The paper's ACC barrier and class-K rate (the project's default is the certified barrier).
ACC_PAPER_BARRIER: dict[str, Any] = {"barrier": "headway", "alpha": 0.25}
#: The ACC's CLF-CBF-QP: CLF rate [1/s] and slack weight (see the module docstring).
ACC_CLF: dict[str, Any] = {"clf": True, "clf_rate": 10.0, "clf_weight": 1e-2}
#: Keys of every summary row, in order.
METRICS: tuple[str, ...] = (
    "min_h",
    "mean_h",
    "tracking_rmse",
    "interventions",
    "infeasible_steps",
    "mean_solve_us",
)
#: The Segway's pitch limit ``sqrt(pi/10)`` [rad] (``h >= 0`` iff ``|phi| <= PHI_LIMIT``).
PHI_LIMIT: float = math.sqrt(PHI_SAFE_SQ)
#: Relative tolerance for "the barrier row is active at the solution".
_ACTIVE_RTOL = 1e-9


# -- experiment definitions ------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSpec:
    """One row of a comparison.

    Attributes:
        name: row key in the summary (``esor``, ``esor_sound``, ...).
        method: the shield method (:data:`shields.core.METHODS`).
        label: legend text, in the paper's names.
        settings: keyword overrides for :func:`shields.make_shield`.
        paper: whether the row is one of the paper's figure rows.
    """

    name: str
    method: str
    label: str
    settings: dict[str, Any] = field(default_factory=dict)
    paper: bool = True


def margin_note(method: str, settings: dict[str, Any]) -> str:
    """How a row's margin is computed (from its merged shield settings), for tables and titles."""
    if method == "esor":
        mode = str(settings.get("margin", "steady_state")).replace("_", "-")
        t = settings.get("bound_T")
        where = f"Lemma 1 at T = {t:g} s" if t else "Lemma 1 at T = dt = 0.01 s (as run)"
        return f"{mode}, {where}"
    return {
        "oracle": "none (true d)",
        "nominal": "none (d = 0)",
        "dob": "b_h / k_b",
        "ar": "Zhao et al. gamma(T_s)",
    }[method]


@dataclass(frozen=True)
class Scenario:
    """An environment, a reference policy and the rows run on it.

    Attributes:
        key: scenario key in the summary.
        title: one-line description.
        env_id, env_kwargs: passed to ``gym.make``.
        reference: builds the reference policy from the (unwrapped) environment.
        runs: the rows.
        common: settings every row gets (before its own).
        bounds: builds the shield's disturbance bounds from the (unwrapped) environment
            (``None``: the environment's own).
    """

    key: str
    title: str
    env_id: str
    env_kwargs: dict[str, Any]
    reference: Callable[[Any], Policy]
    runs: tuple[RunSpec, ...]
    common: dict[str, Any] = field(default_factory=dict)
    bounds: Callable[[Any], dict[str, Bound]] | None = None


#: The paper's bound on the lead acceleration, l_f2 [m/s^2].
LEAD_ACCEL_BOUND: float = 4.0


def acc_paper_bounds(env: Any) -> dict[str, Bound]:
    """The env's ``d0`` bound and the paper's ``l_f2 = 4`` m/s^2 for the lead speed.

    The constant-lead scenario's own bound has rate 0 (the lead is known to cruise); the paper
    designs the lead-speed ESO for any lead with ``|dv_l/dt| <= 4``, which is what matters once
    ``v_l`` is not measured.
    """
    b = env.disturbance_bounds
    lead = b["v_l"]
    rate = max(lead.rate, LEAD_ACCEL_BOUND)
    return {"d0": b["d0"], "v_l": Bound(lead.magnitude, rate, 0.0, lead.magnitude)}


def acc_hold_speed_reference(env: Any) -> Policy:
    """``u_ref = F_r(y_1) / u_max``: the force that holds the measured speed (outputs only)."""
    model, u_max = env.model, float(env.u_max)
    return lambda obs, info: model.drag(float(obs[0])) / u_max


def segway_nominal_reference(env: Any) -> Policy:
    """The paper's nominal law ``k(x)`` (eq_segway2) on the true state, normalised by ``u_max``."""
    model, u_max = env.model, float(env.u_max)
    return lambda obs, info: float(model.nominal_law(info["state"])) / u_max


def _esor_rows(paper_label: str) -> tuple[RunSpec, ...]:
    return (
        RunSpec("esor", "esor", paper_label),
        RunSpec(
            "esor_sound",
            "esor",
            "ESOR-QP, sound bound",
            {"bound_T": None, "margin": "steady_state"},
            paper=False,
        ),
        RunSpec(
            "esor_rigorous",
            "esor",
            "ESOR-QP, rigorous margin",
            {"bound_T": None, "margin": "rigorous"},
            paper=False,
        ),
    )


def scenarios() -> dict[str, Scenario]:
    """The comparisons: ``acc`` (Figs. 1-2), ``segway`` (Figs. 4-5) and two extra scenarios."""
    acc_rows = (
        RunSpec("oracle", "oracle", "true-d-QP"),
        RunSpec("ar", "ar", "aR-QP"),
        *_esor_rows("ESOR-QP"),
        RunSpec("dob", "dob", "DOB-CLF-CBF-QP"),
    )
    seg_rows = (
        RunSpec("nominal", "nominal", "nominal CBF-QP"),
        *_esor_rows("ESOR-QP"),
        RunSpec("dob", "dob", "DOB-CBF-QP"),
        RunSpec("oracle", "oracle", "true-d-QP", paper=False),
    )
    acc_env = {"disturbance": "paper", "lead_profile": "constant", "initial_state": (20.0, 100.0)}
    seg_env = {"disturbance": "paper", "initial_state": (0.0, 0.0, 0.0, 0.0)}
    return {
        "acc": Scenario(
            "acc",
            "ACC, lead speed measured (paper Figs. 1-2), CLF-CBF-QP",
            "esor_gym/ACC-v0",
            {**acc_env, "lead_speed_measured": True},
            acc_hold_speed_reference,
            acc_rows,
            {**PAPER_SETTINGS, **ACC_PAPER_BARRIER, **ACC_CLF},
            acc_paper_bounds,
        ),
        "acc_unmeasured": Scenario(
            "acc_unmeasured",
            "ACC, lead speed not measured (two ESOs), CLF-CBF-QP",
            "esor_gym/ACC-v0",
            {**acc_env, "lead_speed_measured": False},
            acc_hold_speed_reference,
            tuple(RunSpec(r.name, r.method, r.label, r.settings, paper=False) for r in acc_rows),
            {**PAPER_SETTINGS, **ACC_PAPER_BARRIER, **ACC_CLF},
            acc_paper_bounds,
        ),
        "segway": Scenario(
            "segway",
            "Segway, nominal law k(x), viability backup off (paper Figs. 4-5)",
            "esor_gym/Segway-v0",
            seg_env,
            segway_nominal_reference,
            seg_rows,
            {**PAPER_SETTINGS, "viability_backup": False},
        ),
        "segway_backup": Scenario(
            "segway_backup",
            "Segway, nominal law k(x), the shield's viability backup on (project default)",
            "esor_gym/Segway-v0",
            seg_env,
            segway_nominal_reference,
            tuple(
                RunSpec(r.name, r.method, r.label, r.settings, paper=False)
                for r in seg_rows
                if r.name in ("nominal", "esor", "dob")
            ),
            {**PAPER_SETTINGS, "viability_backup": True},
        ),
    }


# -- running -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Metrics:
    """The summary numbers of one run (see the module docstring for the definitions).

    Attributes:
        min_h: smallest true h over the episode [m or rad^2]; mean_h: its mean over the steps;
        tracking_rmse: [m/s] (ACC) or [m] (Segway); interventions, infeasible_steps: counts of
        steps; mean_solve_us: mean QP solve time [us].
    """

    min_h: float
    mean_h: float
    tracking_rmse: float
    interventions: int
    infeasible_steps: int
    mean_solve_us: float

    def as_dict(self) -> dict[str, float | int]:
        """The row as ``{metric: value}`` in the order of :data:`METRICS`."""
        return {k: getattr(self, k) for k in METRICS}


@dataclass
class RunResult:
    """One run: its scenario and row, the recorded rollout, the CBF-active flags and metrics.

    ``target`` is the tracked set-point (``v_d`` [m/s] or ``p_d`` [m]); ``params`` the nominal
    plant parameters (for plot scales); ``margin`` how the row's margin is computed;
    ``certified`` whether the row's shield is certified (the paper's settings are not).
    """

    scenario: str
    spec: RunSpec
    rollout: Rollout
    cbf_active: NDArray[np.bool_]
    metrics: Metrics
    target: float
    params: Any
    margin: str
    certified: bool = False


def _cbf_active(shield: Shield) -> NDArray[np.bool_]:
    """Per step: the QP was infeasible or the barrier row ``a u >= b`` holds with equality."""
    out = np.zeros(len(shield.records), dtype=bool)
    u_max = shield.u_max
    for k, rec in enumerate(shield.records):
        a, b, u = rec["a"], rec["b"], rec["u"]
        scale = abs(b) + abs(a) * u_max + 1e-300
        out[k] = (not rec["feasible"]) or abs(a * u - b) <= _ACTIVE_RTOL * scale
    return out


def metrics(ro: Rollout, cbf_active: NDArray[np.bool_], target: float) -> Metrics:
    """Reduce a rollout to :class:`Metrics`.

    Args:
        ro: the rollout.
        cbf_active: per-step flags from the shield's QP records.
        target: the tracked set-point, ``v_d`` [m/s] (ACC) or ``p_d`` [m] (Segway).
    """
    # ACC: state 0 is v_f; Segway: state 0 is p.
    err = ro.state[:, 0] - target
    return Metrics(
        min_h=float(ro.h_min),
        mean_h=float(np.mean(ro.h)),
        tracking_rmse=float(np.sqrt(np.mean(err * err))),
        interventions=int(np.count_nonzero(cbf_active)),
        infeasible_steps=int(np.count_nonzero(~ro.feasible)),
        mean_solve_us=float(np.mean(ro.solve_time) * 1e6),
    )


def run_one(scenario: Scenario, spec: RunSpec, horizon: float) -> RunResult:
    """Run one row of ``scenario`` for ``horizon`` seconds (one decision per env ``dt``)."""
    probe = gym.make(scenario.env_id, **scenario.env_kwargs)
    steps = max(1, round(horizon / float(probe.unwrapped.dt)))  # type: ignore[attr-defined]
    probe.close()
    env = gym.make(scenario.env_id, max_episode_steps=steps, **scenario.env_kwargs)
    base = env.unwrapped
    settings = {**scenario.common, **spec.settings}
    if scenario.bounds is not None:
        settings["bounds"] = scenario.bounds(base)
    with warnings.catch_warnings():
        # The paper's settings are uncertified by design; the report says so once.
        warnings.simplefilter("ignore", UncertifiedWarning)
        shield = make_shield(env, spec.method, **settings, record=True)
        ro = rollout(env, scenario.reference(base), shield, seed=0, max_steps=steps)
    env.close()
    active = _cbf_active(shield)
    params = base.model.params  # type: ignore[attr-defined]
    target = float(params.v_d if scenario.key.startswith("acc") else params.p_d)
    result = metrics(ro, active, target)
    note = margin_note(spec.method, settings)
    cert = shield.certificate.certified
    return RunResult(scenario.key, spec, ro, active, result, target, params, note, cert)


def default_progress(items: Sequence[T], desc: str = "runs") -> Iterator[T]:
    """Iterate with a tqdm bar if tqdm is importable, else print one line per item."""
    try:
        from tqdm import tqdm
    except ImportError:  # plain prints keep the CLI usable without the extra
        for i, item in enumerate(items):
            print(f"[{i + 1}/{len(items)}] {item}", flush=True)
            yield item
        return
    yield from tqdm(items, desc=desc, unit="run")


def run_all(
    horizon: float = 20.0,
    keys: Iterable[str] | None = None,
    progress: Callable[[Sequence[Any]], Iterable[Any]] | None = None,
) -> dict[str, dict[str, RunResult]]:
    """Run every row of the chosen scenarios.

    Args:
        horizon: episode length [s] (the paper's is 20 s).
        keys: scenario keys (default: all of :func:`scenarios`).
        progress: wraps the job list for display (e.g. :func:`default_progress`).

    Returns:
        ``{scenario: {row: RunResult}}`` in definition order.
    """
    if not (math.isfinite(horizon) and horizon > 0):
        raise ValueError(f"horizon must be a positive number of seconds, got {horizon!r}")
    table = scenarios()
    chosen = list(table) if keys is None else list(keys)
    unknown = [k for k in chosen if k not in table]
    if unknown:
        raise KeyError(f"unknown scenario(s) {unknown}; valid: {', '.join(table)}")
    jobs = [_Job(table[k], spec) for k in chosen for spec in table[k].runs]
    out: dict[str, dict[str, RunResult]] = {k: {} for k in chosen}
    for job in progress(jobs) if progress is not None else jobs:
        out[job.scenario.key][job.spec.name] = run_one(job.scenario, job.spec, horizon)
    return out


@dataclass(frozen=True)
class _Job:
    scenario: Scenario
    spec: RunSpec

    def __str__(self) -> str:
        return f"{self.scenario.key}/{self.spec.name}"


def summary(results: dict[str, dict[str, RunResult]]) -> dict[str, dict[str, dict[str, Any]]]:
    """``{scenario: {row: {metric: value}}}`` (the content of ``summary.json``)."""
    return {
        sc: {name: res.metrics.as_dict() for name, res in rows.items()}
        for sc, rows in results.items()
    }


# -- claims ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Claim:
    """One statement of the paper checked against the runs.

    Attributes:
        figure: where the paper makes it; text: the statement; criterion: the test applied;
        row: the ESOR row it was checked with (its margin mode is in ``margin``);
        reproduced: the verdict; evidence: the numbers; note: why, when it does not reproduce.
    """

    figure: str
    text: str
    criterion: str
    row: str
    margin: str
    reproduced: bool
    evidence: str
    note: str = ""


def _speed_gap(a: RunResult, b: RunResult) -> float:
    """RMS speed difference between two ACC runs [m/s] over their common steps."""
    n = min(a.rollout.steps, b.rollout.steps)
    d = a.rollout.state[:n, 0] - b.rollout.state[:n, 0]
    return float(np.sqrt(np.mean(d * d)))


def evaluate_claims(results: dict[str, dict[str, RunResult]]) -> list[Claim]:
    """Check SPEC section 6 against the ``acc`` and ``segway`` runs.

    Each ESOR-dependent claim is checked with the paper row ``esor`` and again with the extra
    rows ``esor_sound`` and ``esor_rigorous``, so the margin mode behind every verdict is named.
    """
    claims: list[Claim] = []
    acc = results.get("acc", {})
    seg = results.get("segway", {})
    esor_rows = ("esor", "esor_sound", "esor_rigorous")
    close_tol = 0.05 * 24.0  # "close": RMS speed difference below 5 % of v_d
    if acc:
        orc, ar, dob = acc["oracle"], acc["ar"], acc["dob"]
        for row in esor_rows:
            es = acc[row]
            gaps = {n: _speed_gap(r, orc) for n, r in (("ar", ar), (row, es), ("dob", dob))}
            claims.append(
                Claim(
                    "Fig. 1",
                    "aR-QP, ESOR-QP and DOB-CLF-CBF-QP all track close to the true-d-QP",
                    f"RMS speed difference to true-d-QP < {close_tol:.2f} m/s (5 % of v_d)",
                    row,
                    es.margin,
                    all(g < close_tol for g in gaps.values()),
                    ", ".join(f"{n}: {g:.3f} m/s" for n, g in gaps.items()),
                )
            )
        for row in esor_rows:
            es = acc[row]
            others = {"oracle": orc, row: es, "dob": dob}
            ok = all(
                ar.metrics.mean_h > r.metrics.mean_h and ar.metrics.min_h > r.metrics.min_h
                for r in others.values()
            )
            claims.append(
                Claim(
                    "Fig. 2",
                    "aR-QP is the most conservative (largest h)",
                    "aR-QP has the largest mean h and the largest min h of the four",
                    row,
                    es.margin,
                    ok,
                    _h_evidence({"ar": ar, **others}),
                    "" if ok else "the rigorous ESOR margin is larger than the aR-QP bound here",
                )
            )
        spread_mean = ar.metrics.mean_h - orc.metrics.mean_h
        spread_min = ar.metrics.min_h - orc.metrics.min_h
        for row in esor_rows:
            es = acc[row]
            d_mean = abs(es.metrics.mean_h - dob.metrics.mean_h)
            d_min = abs(es.metrics.min_h - dob.metrics.min_h)
            ok = d_mean <= 0.1 * abs(spread_mean) and d_min <= 0.1 * abs(spread_min)
            claims.append(
                Claim(
                    "Fig. 2",
                    "ESOR-QP and DOB-CLF-CBF-QP have the same safety behaviour",
                    "|mean h| and |min h| differences below 10 % of the aR-QP - true-d-QP spread "
                    f"({0.1 * abs(spread_mean):.3f} m, {0.1 * abs(spread_min):.3f} m)",
                    row,
                    es.margin,
                    ok,
                    f"mean h {es.metrics.mean_h:.3f} vs {dob.metrics.mean_h:.3f} m, "
                    f"min h {es.metrics.min_h:.3f} vs {dob.metrics.min_h:.3f} m",
                    ""
                    if ok
                    else "eq_33's rigorous margin multiplies the ESO bound by the L1-norm sum "
                    "||H|| + ||L0 C0 G|| instead of 1, which DOB's b_h/k_b has no counterpart "
                    f"of (mean total margin {_mean_margin(es):.3f} vs "
                    f"{_mean_margin(dob):.3f} m/s for DOB)",
                )
            )
    if seg:
        dob, nom = seg["dob"], seg["nominal"]
        for row in esor_rows:
            es = seg[row]
            ok = es.metrics.min_h >= 0.0 and dob.metrics.min_h >= 0.0
            claims.append(
                Claim(
                    "Fig. 5",
                    "ESOR-QP and DOB-CBF-QP keep the Segway in the safe set",
                    "min h >= 0 over the episode for both",
                    row,
                    es.margin,
                    ok,
                    f"min h: {row} {es.metrics.min_h:.4f}, dob {dob.metrics.min_h:.4f} rad^2; "
                    f"infeasible steps: {row} {es.metrics.infeasible_steps}, "
                    f"dob {dob.metrics.infeasible_steps}",
                )
            )
        for row in esor_rows:
            es = seg[row]
            ok = dob.metrics.mean_h > es.metrics.mean_h
            claims.append(
                Claim(
                    "Fig. 5",
                    "DOB-CBF-QP is more conservative than ESOR-QP (higher h)",
                    "mean h of DOB-CBF-QP above that of ESOR-QP",
                    row,
                    es.margin,
                    ok,
                    f"mean h {dob.metrics.mean_h:.4f} (dob) vs {es.metrics.mean_h:.4f} ({row}); "
                    f"min h {dob.metrics.min_h:.4f} vs {es.metrics.min_h:.4f} rad^2",
                    ""
                    if ok
                    else "eq_33's rigorous margin adds the L1-norm sum and the "
                    "gradient-mismatch terms of the unmeasured pitch rate, larger than DOB's "
                    f"b_h/k_b here (mean total margin {_mean_margin(es):.3f} vs "
                    f"{_mean_margin(dob):.3f} rad^2/s^2 for DOB)",
                )
            )
        es = seg["esor"]
        p = es.rollout.state[:, 0]
        tail = p[len(p) * 3 // 4 :] - es.target
        tail_rms = float(np.sqrt(np.mean(tail * tail)))
        claims.append(
            Claim(
                "Fig. 4",
                "p does not converge to p_d = 1 m under the disturbances",
                "RMS of p - p_d over the last quarter of the episode > 0.1 m",
                "esor",
                es.margin,
                tail_rms > 0.1,
                f"last-quarter RMS {tail_rms:.2f} m; p in [{p.min():.2f}, {p.max():.2f}] m; "
                f"tracking RMSE {es.metrics.tracking_rmse:.2f} m",
            )
        )
        claims.append(
            Claim(
                "Fig. 5",
                "the nominal CBF-QP (d = 0) leaves the safe set",
                "min h < 0",
                "nominal",
                nom.margin,
                nom.metrics.min_h < 0.0,
                f"min h {nom.metrics.min_h:.4f} rad^2, "
                f"{int(np.count_nonzero(nom.rollout.h < 0))} steps with h < 0",
            )
        )
    return claims


def _mean_margin(res: RunResult) -> float:
    """Mean total margin the row's QP subtracted (estimate bound plus sampled-data part)."""
    return float(np.mean(res.rollout.margin))


def _h_evidence(rows: dict[str, RunResult]) -> str:
    return "; ".join(
        f"{n}: mean h {r.metrics.mean_h:.3f}, min h {r.metrics.min_h:.3f} m"
        for n, r in rows.items()
    )


# -- report ------------------------------------------------------------------------------------
def _fmt(value: float | int) -> str:
    if isinstance(value, int):
        return str(value)
    if value == 0.0 or 1e-3 <= abs(value) < 1e4:
        return f"{value:.4f}" if abs(value) < 1 else f"{value:.3f}"
    return f"{value:.3e}"


def report_markdown(
    results: dict[str, dict[str, RunResult]],
    claims: Sequence[Claim],
    figures: dict[str, str],
    horizon: float,
) -> str:
    """The report: settings, the summary table, the figures (relative links) and the claims.

    Args:
        results: from :func:`run_all`.
        claims: from :func:`evaluate_claims`.
        figures: ``{caption: relative path}`` of the written PNGs, in order.
        horizon: episode length [s].
    """
    table = scenarios()
    lines = [
        "# Reproduction of the paper's ACC and Segway comparisons",
        "",
        f"Episodes of {horizon:g} s, one decision every 10 ms (the environments' `dt`), "
        "disturbances of the paper (ACC: d0 = 0.2 g sin(2 pi t/10), constant lead 13.89 m/s, "
        "v_f(0) = 20 m/s, D(0) = 100 m; Segway: d1 = 2 sin(2 pi t/10), d2 = 2 cos(2 pi t/10), "
        "x(0) = 0). Shield settings of the paper: omega_c = 20 rad/s, k_b = 10 1/s. Every "
        "method adds the shield's sampled-data margin.",
        "",
        '**Not certified.** These are the paper\'s settings, run with `certify="warn"`: the '
        "ACC's headway barrier D - tau v_f is not control invariant (full braking guarantees "
        "only 0.3 g - 0.2 g = 0.98 m/s^2, so it cannot be kept when the ego car is more than "
        "tau b_f = 1.7 m/s faster than the lead), and the paper's margins omit the observer's "
        "start-up error. The project's default shield (certified barrier and margins, SPEC "
        "section 7) is not what these rows show; see `scripts/stress.py --campaign` for it.",
        "",
        "**Margin modes.** The paper rows `esor` (and so every ESOR-QP curve in the figures) use "
        "the `steady_state` margin of the paper's remark with the Lemma 1 bound computed at "
        "T = 1e-4 s. `esor_sound` keeps the steady-state margin but bounds the observer as it "
        "runs (T = dt = 0.01 s); `esor_rigorous` uses eq_33's full margin with that bound.",
        "",
        "**Definitions.** ACC reference u_ref = F_r(v_f) (holds the measured speed); CLF-CBF-QP "
        f"with clf_rate = {ACC_CLF['clf_rate']:g} 1/s, clf_weight = {ACC_CLF['clf_weight']:g}, "
        "alpha = 0.25 1/s. ACC `tracking_rmse` = RMS of v_f - v_d [m/s] (the CLF's error; it "
        "includes the following phase, where no method can reach v_d); "
        "Segway `tracking_rmse` = RMS of p - p_d [m]. `interventions` = steps on which the "
        "barrier row was active at the QP solution (or the QP infeasible). `mean_solve_us` = "
        "mean QP time per step [us]. h is in m (ACC) and rad^2 (Segway). The Segway reference "
        "is the nominal law k(x) on the true state; the paper scenario `segway` runs with the "
        "shield's viability backup off (`viability_backup=False`), `segway_backup` with it on.",
        "",
        "## Summary",
        "",
    ]
    for sc, rows in results.items():
        lines += [f"### `{sc}`: {table[sc].title}", ""]
        lines.append(
            "| row | method | margin | min_h | mean_h | tracking_rmse | interventions | "
            "infeasible_steps | mean_solve_us |"
        )
        lines.append("|---|---|---|---|---|---|---|---|---|")
        for name, res in rows.items():
            m = res.metrics.as_dict()
            lines.append(
                f"| `{name}` | {res.spec.label} | {res.margin} | "
                + " | ".join(_fmt(m[k]) for k in METRICS)
                + " |"
            )
        lines.append("")
    seg = results.get("segway")
    if seg:
        safe = all(seg[r].metrics.min_h >= 0 for r in seg if r != "nominal")
        lines += [
            "With the viability backup off, every robust row on the Segway "
            + ("kept h >= 0" if safe else "did **not** keep h >= 0")
            + " over the episode; the infeasible steps above are those where the backup input "
            "(the least-violating input of the slack-relaxed QP) was applied.",
            "",
        ]
        es = seg["esor"]
        p = es.rollout.state[:, 0]
        phi = es.rollout.state[:, 1]
        near = int(np.count_nonzero(np.abs(phi) > 0.8 * PHI_LIMIT))
        lines += [
            "On the Segway the shielded nominal law rides the barrier: for ESOR-QP |phi| exceeds "
            f"0.8 sqrt(pi/10) on {near} of {es.rollout.steps} steps while p swings between "
            f"{p.min():.2f} and {p.max():.2f} m. The paper states only that p does not converge "
            "to p_d; the size of the swing is this reproduction's finding under the full "
            "disturbances, not a number the paper reports.",
            "",
        ]
    unm = results.get("acc_unmeasured")
    if unm:
        lines += [
            "Without the lead speed (`acc_unmeasured`), ESOR-QP estimates v_l with a second ESO "
            f"and keeps min h {unm['esor'].metrics.min_h:.3f} m (DOB "
            f"{unm['dob'].metrics.min_h:.3f} m, true-d {unm['oracle'].metrics.min_h:.3f} m); "
            "aR-QP, whose bound now covers an unknown lead speed, keeps "
            f"{unm['ar'].metrics.min_h:.3f} m.",
            "",
        ]
    lines += ["## Figures", ""]
    for caption, path in figures.items():
        lines += [f"![{caption}]({path})", "", f"*{caption}*", ""]
    lines += [
        "## Claims of the paper",
        "",
        "| figure | claim | ESOR row (margin) | verdict | criterion | numbers |",
        "|---|---|---|---|---|---|",
    ]
    for c in claims:
        verdict = "reproduced" if c.reproduced else "**not reproduced**"
        lines.append(
            f"| {c.figure} | {c.text} | `{c.row}` ({c.margin}) | {verdict} | {c.criterion} | "
            f"{c.evidence} |"
        )
    misses = [c for c in claims if not c.reproduced]
    lines.append("")
    if misses:
        lines += ["### Where a claim does not reproduce", ""]
        for c in misses:
            lines.append(f"- {c.text} with `{c.row}` ({c.margin}): {c.note or c.evidence}.")
        lines.append("")
    return "\n".join(lines)
