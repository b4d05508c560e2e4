"""What a shield can promise: the certificate computed at construction (SPEC section 7).

A shield's promise is that, for every disturbance, lead behaviour, noise and start inside the
bounds its environment declares, the true barrier value stays non-negative at and between
decisions. That holds only if the set the shield defends is control invariant under the input
limit for those bounds, with the observer's error bounds and the sampled-data margin inside.
Each plant checks the conditions that prove it (:mod:`shields.plants`) and returns them as a
:class:`Certificate`; :func:`shields.make_shield` raises :class:`UncertifiedError` on a failed
one unless told otherwise (``certify="warn"`` or ``"off"``).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

__all__ = ["CERTIFY_MODES", "Certificate", "Check", "UncertifiedError", "UncertifiedWarning"]

#: Accepted values of ``make_shield(..., certify=)``.
CERTIFY_MODES: tuple[str, ...] = ("raise", "warn", "off")


class UncertifiedError(ValueError):
    """The shield's guarantee cannot be certified for this configuration.

    The message names every violated condition and how to fix it; ``certificate`` holds the
    numbers that were checked.
    """

    def __init__(self, certificate: Certificate) -> None:
        self.certificate = certificate
        super().__init__(certificate.message())


class UncertifiedWarning(UserWarning):
    """Issued for an uncertified shield built with ``certify="warn"`` (and for unsafe starts)."""


@dataclass(frozen=True)
class Check:
    """One condition of a certificate: ``value`` must not exceed ``limit`` (or be True).

    Attributes:
        name: short identifier (``"dt"``, ``"braking"``, ...).
        passed: whether the condition holds.
        value, limit: the numbers compared (NaN where the check is a yes/no property).
        condition: what is required, in words, with units.
        fix: what to change when it fails (empty when passed).
    """

    name: str
    passed: bool
    value: float
    limit: float
    condition: str
    fix: str = ""

    def describe(self) -> str:
        """``condition (value vs limit)``, plus the fix if the check failed."""
        nums = ""
        if not (math.isnan(self.value) and math.isnan(self.limit)):
            nums = f" [{self.value:.6g} vs limit {self.limit:.6g}]"
        text = f"{self.condition}{nums}"
        if not self.passed and self.fix:
            text += f"; fix: {self.fix}"
        return text


@dataclass(frozen=True)
class Certificate:
    """Whether a shield's safe set is provably control invariant for the declared bounds.

    Attributes:
        certified: every check passed.
        reasons: one line per failed check: the violated condition and its fix (empty if
            certified).
        checks: every condition that was checked, passed or not, with its numbers.
        numbers: the constants the checks were computed from (guaranteed braking, margins,
            largest certified period, ...), by name, in SI units.
        assumptions: what the guarantee rests on beyond the checks (for example "starts inside
            the certified set" or "the declared start is at rest"); stated, not checked.
        plant, method, barrier: what was certified.
    """

    certified: bool
    reasons: tuple[str, ...]
    checks: tuple[Check, ...]
    numbers: dict[str, float] = field(default_factory=dict)
    assumptions: tuple[str, ...] = ()
    plant: str = ""
    method: str = ""
    barrier: str = ""

    @classmethod
    def from_checks(
        cls,
        checks: list[Check] | tuple[Check, ...],
        *,
        numbers: dict[str, float] | None = None,
        assumptions: tuple[str, ...] = (),
        plant: str = "",
        method: str = "",
        barrier: str = "",
    ) -> Certificate:
        """Build a certificate: certified iff every check passed; reasons from the failures."""
        checks = tuple(checks)
        reasons = tuple(c.describe() for c in checks if not c.passed)
        return cls(
            certified=not reasons,
            reasons=reasons,
            checks=checks,
            numbers=dict(numbers or {}),
            assumptions=tuple(assumptions),
            plant=plant,
            method=method,
            barrier=barrier,
        )

    def check(self, name: str) -> Check:
        """The check called ``name`` (KeyError if there is none)."""
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(f"no check {name!r}; checks: {', '.join(c.name for c in self.checks)}")

    def message(self) -> str:
        """A readable account: what was certified and, if not, every violated condition."""
        what = " ".join(x for x in (self.plant, self.method, f"barrier={self.barrier}") if x)
        if self.certified:
            k = len(self.checks)
            held = "1 condition holds" if k == 1 else f"{k} conditions hold"
            return f"{what}: certified ({held})"
        lines = [f"{what}: not certified, {len(self.reasons)} condition(s) violated:"]
        lines += [f"  - {r}" for r in self.reasons]
        lines.append("  (certify='warn' runs it anyway, without the guarantee)")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.message()


def enforce(certificate: Certificate, certify: str) -> None:
    """Apply ``certify``: raise (``"raise"``), warn (``"warn"``) or nothing (``"off"``)."""
    if certify not in CERTIFY_MODES:
        raise ValueError(f"unknown certify mode {certify!r}; valid: {', '.join(CERTIFY_MODES)}")
    if certificate.certified or certify == "off":
        return
    if certify == "raise":
        raise UncertifiedError(certificate)
    warnings.warn(certificate.message(), UncertifiedWarning, stacklevel=3)
