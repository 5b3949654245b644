"""Quality gates: rules checked against each log's output files after a batch run.

Two kinds of rule, both read from the files a run leaves in its folder (``calibration.yaml`` and
``residuals.json``), so a gate gives the same verdict for a local run, a Dask run, or a folder
checked later:

* ``--fail-on``: ``<sensor>.<field> <op> <number>``; the gate fails when the comparison holds.
  ``<field>`` is a calibration parameter (its ``value``, or ``.value``/``.sigma`` explicitly;
  vector and matrix elements by index, ``imu.gyro_bias[2].sigma`` or ``mag.soft_iron[0][1]``;
  without an index every element is checked) or a residual statistic of the sensor
  (``gnss.whitened_rms``, or one component's: ``gnss.e.whitened_rms``).
* ``--max-drift``: ``<sensor>.<param>[i]=<limit>`` against a reference calibration; the gate
  fails when |estimate − reference| exceeds the limit: a number (the parameter's unit),
  ``N%`` of |reference|, or ``Nsigma`` (in combined sigmas of estimate and reference).

Rules are parsed and checked against the config before any log runs, so a typo is exit code 2
with one line, not a gate that silently never fires.
"""

from __future__ import annotations

import math
import operator
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from roamcal.config import Config, did_you_mean, load_calibration
from roamcal.config.validate import quote
from roamcal.errors import ConfigError, RoamcalError
from roamcal.models import SPECS

#: Residual statistics a ``--fail-on`` rule may name (keys of residuals.json, per sensor and
#: per component).
RESIDUAL_STATS = (
    "count", "mean", "rms", "whitened_rms", "p50", "p95", "max", "downweighted", "outliers",
)

OPS: dict[str, Callable[[float, float], bool]] = {
    ">=": operator.ge, "<=": operator.le, ">": operator.gt, "<": operator.lt,
}

_RULE = re.compile(r"^\s*(?P<path>[^<>=]+?)\s*(?P<op>>=|<=|>|<)\s*(?P<num>[^<>=\s]+)\s*$")
_DRIFT = re.compile(r"^\s*(?P<path>[^=]+?)\s*=\s*(?P<num>[^=\s%]+?)\s*(?P<unit>%|sigma)?\s*$")
_SEGMENT = re.compile(r"\.?(?P<name>[A-Za-z_][\w-]*)(?P<idx>(?:\[\s*\d+\s*(?:,\s*\d+\s*)?\])*)")
_INDEX = re.compile(r"\d+")
_COMMA = re.compile(r",(?![^\[]*\])")


#: Longest rule read (a real rule is a few dozen characters); longer text is refused unparsed.
MAX_RULE_CHARS = 500


class GateError(RoamcalError):
    """A gate rule or reference file is malformed or names something the config lacks."""


@dataclass(frozen=True)
class Target:
    """What a rule reads: a parameter element (value or sigma) or a residual statistic."""

    sensor: str
    field: str
    index: tuple[int, ...] | None = None  # None: every element
    attr: str = "value"  # value | sigma (parameters only)
    component: str | None = None  # residual component, e.g. "e" of gnss
    is_param: bool = True

    @property
    def label(self) -> str:
        """Return the canonical spelling, e.g. ``imu.gyro_bias[2].sigma``."""
        if not self.is_param:
            comp = f".{self.component}" if self.component else ""
            return f"{self.sensor}{comp}.{self.field}"
        idx = "".join(f"[{i}]" for i in self.index) if self.index is not None else ""
        attr = ".sigma" if self.attr == "sigma" else ""
        return f"{self.sensor}.{self.field}{idx}{attr}"


@dataclass(frozen=True)
class Rule:
    """One ``--fail-on`` rule: fail when ``target op threshold``."""

    text: str
    target: Target
    op: str
    threshold: float

    @property
    def name(self) -> str:
        """Return the rule as shown in reports."""
        return f"{self.target.label}{self.op}{self.threshold:g}"


@dataclass(frozen=True)
class Drift:
    """One ``--max-drift`` rule: fail when |estimate − reference| exceeds ``limit``."""

    text: str
    target: Target
    limit: float
    unit: str  # "abs" | "%" | "sigma"
    reference: tuple[float, ...]  # reference values of the checked elements
    reference_sigma: tuple[float, ...] | None

    @property
    def name(self) -> str:
        """Return the rule as shown in reports."""
        suffix = {"abs": "", "%": "%", "sigma": "sigma"}[self.unit]
        return f"drift {self.target.label}={self.limit:g}{suffix}"


@dataclass(frozen=True)
class GateResult:
    """The verdict of one rule on one log."""

    log: str
    gate: str
    passed: bool
    value: float | None
    message: str


# ----------------------------------------------------------------------------- parsing


def _fail(text: str, why: str) -> GateError:
    """Return the one-line error of a bad rule."""
    return GateError(f"gate {text!r}: {why}")


def _number(text: str, rule: str) -> float:
    """Parse a finite number of a rule."""
    try:
        value = float(text)
    except ValueError:
        raise _fail(rule, f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise _fail(rule, f"{text!r} is not a finite number")
    return value


def _segments(path: str, rule: str) -> list[tuple[str, tuple[int, ...]]]:
    """Split ``a.b[1][2].c`` into names with their indices."""
    out: list[tuple[str, tuple[int, ...]]] = []
    pos = 0
    while pos < len(path):
        m = _SEGMENT.match(path, pos)
        if m is None or (pos > 0 and path[pos] != "."):
            raise _fail(rule, f"cannot read {path[pos:]!r}; write e.g. gnss.whitened_rms, "
                              "wheels.k_speed.sigma or imu.gyro_bias[2].sigma")
        out.append((m["name"], tuple(int(i) for i in _INDEX.findall(m["idx"]))))
        pos = m.end()
    if len(out) < 2:
        raise _fail(rule, f"{path!r} names no field; write <sensor>.<parameter or statistic>")
    return out


def _target(path: str, rule: str, config: Config, drift: bool = False) -> Target:
    """Resolve a rule's path against the config (sensor, parameter shape, what is estimated)."""
    segs = _segments(path, rule)
    sensor, sidx = segs[0]
    if sidx:
        raise _fail(rule, f"the sensor name {sensor!r} takes no index")
    if sensor not in config.sensors:
        hint = did_you_mean(sensor, config.sensors)
        raise _fail(rule, f"no sensor {sensor!r} in {config.path}{hint};"
                          f" sensors: {', '.join(config.sensors)}")
    sc = config.sensors[sensor]
    spec = SPECS[sc.kind]
    field, idx = segs[1]
    if field in spec.param_names:
        return _param_target(rule, sc.name, spec.param(field).shape, field, idx, segs[2:],
                             field in sc.estimate, drift)
    if drift:
        hint = did_you_mean(field, spec.param_names)
        raise _fail(rule, f"{sensor} ({sc.kind.value}) has no parameter {field!r}{hint}; "
                          f"it has {', '.join(spec.param_names)}")
    rest = [s for s, _ in segs[1:]]
    if any(i for _, i in segs[1:]):
        raise _fail(rule, "residual statistics take no index")
    if len(rest) == 1 and rest[0] in RESIDUAL_STATS:
        return Target(sensor, rest[0], is_param=False)
    if len(rest) == 2 and rest[1] in RESIDUAL_STATS:
        return Target(sensor, rest[1], component=rest[0], is_param=False)
    word = rest[-1]
    hint = did_you_mean(word, (*spec.param_names, *RESIDUAL_STATS))
    raise _fail(rule, f"{sensor} ({sc.kind.value}) has no parameter or residual statistic "
                      f"{'.'.join(rest)!r}{hint}; "
                      f"parameters: {', '.join(spec.param_names)}; statistics: "
                      f"{', '.join(RESIDUAL_STATS)}")


def _param_target(rule: str, sensor: str, shape: tuple[int, ...], field: str,
                  idx: tuple[int, ...], rest: list[tuple[str, tuple[int, ...]]],
                  estimated: bool, drift: bool) -> Target:
    """Build a parameter target, checking the index against the shape and the attribute."""
    if idx:
        flat = len(idx) == 1 and len(shape) == 2  # soft_iron[5] is row 1, column 2
        fits = (idx[0] < shape[0] * shape[1]) if flat else (
            len(idx) == len(shape) and all(i < n for i, n in zip(idx, shape, strict=True)))
        if not fits:
            want = "no index (it is a number)" if not shape else f"shape {list(shape)}"
            raise _fail(rule, f"index {list(idx)} does not fit {sensor}.{field}: {want}")
        if flat:
            idx = divmod(idx[0], shape[1])
    attr = "value"
    if rest:
        if len(rest) > 1 or rest[0][1] or rest[0][0] not in ("value", "sigma"):
            raise _fail(rule, f"after {sensor}.{field} expected .value or .sigma")
        attr = rest[0][0]
    if attr == "sigma" and drift:
        raise _fail(rule, "drift is checked on values; drop '.sigma'")
    if attr == "sigma" and not estimated:
        raise _fail(rule, f"{sensor}.{field} is held fixed (not in the config's estimate:), so "
                          f"it has no sigma")
    return Target(sensor, field, idx if idx else None, attr)


def _bounded(text: str) -> str:
    """Return a rule without its outer blanks (GateError if longer than MAX_RULE_CHARS).

    The rule patterns then run in time linear in the rule's length.
    """
    text = text.strip()
    if len(text) > MAX_RULE_CHARS:
        raise GateError(f"gate {text[:40]!r}...: {len(text)} characters, longer than any rule "
                        f"({MAX_RULE_CHARS} at most); write e.g. gnss.whitened_rms>2")
    return text


def parse_rule(text: str, config: Config) -> Rule:
    """Parse one ``--fail-on`` rule, e.g. ``gnss.whitened_rms>2`` (GateError if malformed)."""
    text = _bounded(text)
    m = _RULE.match(text)
    if m is None:
        raise _fail(text, "expected <sensor>.<field> <op> <number> with op one of > >= < <=, "
                          "e.g. gnss.whitened_rms>2")
    return Rule(text, _target(m["path"], text, config), m["op"], _number(m["num"], text))


def load_reference(path: str | Path) -> dict[str, Any]:
    """Read a reference calibration (the calibration reader's message, as a GateError)."""
    try:
        return load_calibration(path, what="reference calibration")
    except ConfigError as err:
        raise GateError(str(err)) from None


def _ref_entry(ref: Mapping[str, Any], ref_path: str, t: Target, rule: str) -> Any:
    """Return the reference's entry of a parameter (GateError naming the key if absent)."""
    entry = ref["sensors"].get(t.sensor)
    if isinstance(entry, dict):
        entry = entry.get(t.field)
    if entry is None:
        raise _fail(rule, f"{ref_path} has no sensors.{t.sensor}.{t.field}")
    return entry


def parse_drift(text: str, config: Config, reference: Mapping[str, Any],
                ref_path: str = "<reference>") -> Drift:
    """Parse one ``--max-drift`` rule, e.g. ``wheels.k_speed=0.5%``, against a reference."""
    text = _bounded(text)
    m = _DRIFT.match(text)
    if m is None:
        raise _fail(text, "expected <sensor>.<param>=<limit> with limit a number, N% or "
                          "Nsigma, e.g. wheels.k_speed=0.5%")
    target = _target(m["path"], text, config, drift=True)
    limit = _number(m["num"], text)
    if limit < 0:
        raise _fail(text, "the drift limit must not be negative")
    unit = {"%": "%", "sigma": "sigma"}.get(m["unit"] or "", "abs")
    entry = _ref_entry(reference, ref_path, target, text)
    value = entry.get("value") if isinstance(entry, dict) else entry
    sigma = entry.get("sigma") if isinstance(entry, dict) else None
    shape = SPECS[config.sensors[target.sensor].kind].param(target.field).shape
    _check_reference(text, f"{ref_path}: sensors.{target.sensor}.{target.field}", value, sigma,
                     shape)
    try:
        ref = _elements(value, target.index)
        ref_sigma = None if sigma is None else _elements(
            np.broadcast_to(np.asarray(sigma, dtype=np.float64), np.shape(value)), target.index)
    except (TypeError, ValueError, IndexError):
        raise _fail(text, f"{ref_path}: sensors.{target.sensor}.{target.field} has no number "
                          f"at {target.label}") from None
    if unit == "%" and any(r == 0 for r in ref):
        raise _fail(text, f"the reference value of {target.label} is 0, so a % limit means "
                          f"nothing; give an absolute limit")
    return Drift(text, target, limit, unit, ref, ref_sigma)


def _check_reference(rule: str, where: str, value: Any, sigma: Any,
                     shape: tuple[int, ...]) -> None:
    """Refuse a reference entry whose value is not finite numbers of the parameter's shape, or
    whose sigma is not null or non-negative finite numbers of that shape (or one number)."""
    want = "a number" if not shape else f"shape {list(shape)}"
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _fail(rule, f"{where}.value is {quote(value)}, not {want}") from None
    if arr.shape != shape and not (len(shape) == 2 and arr.shape == (shape[0] * shape[1],)):
        raise _fail(rule, f"{where}.value is {quote(value)}, not {want}")
    if not np.isfinite(arr).all():
        raise _fail(rule, f"{where}.value holds {quote(value)}: expected finite numbers")
    if sigma is None:
        return
    try:
        sig = np.asarray(sigma, dtype=np.float64)
        np.broadcast_to(sig, arr.shape)
    except (TypeError, ValueError):
        raise _fail(rule, f"{where}.sigma is {quote(sigma)}, not null or {want} of sigmas"
                    ) from None
    if not (np.isfinite(sig) & (sig >= 0)).all():
        raise _fail(rule, f"{where}.sigma holds {quote(sigma)}: expected sigmas >= 0 "
                          f"(or null)")


def parse_gates(fail_on: Sequence[str], max_drift: Sequence[str], reference: str | Path | None,
                config: Config, *, track: bool = False) -> list[Rule | Drift]:
    """Parse every rule up front (GateError on the first bad one).

    ``track``: the runs track with a given calibration and estimate none, so only residual
    statistics can be gated.
    """
    if track and max_drift:
        raise GateError("--max-drift compares estimated parameters, and a --track run "
                        "estimates none; gate residual statistics instead")
    if max_drift and reference is None:
        raise GateError("--max-drift needs --reference REF.yaml (the calibration to compare with)")
    for option, items in (("--fail-on", fail_on), ("--max-drift", max_drift)):
        for item in items:
            if not item.strip(" \t\n,"):
                raise GateError(f"{option} {quote(item)}: an empty rule (an unset variable in a CI "
                                f"script?); give a rule such as gnss.whitened_rms>2, or leave "
                                f"{option} out")
    if reference is not None and not max_drift:
        raise GateError("--reference needs at least one --max-drift rule, e.g. "
                        "--max-drift wheels.k_speed=0.5%")
    rules: list[Rule | Drift] = [parse_rule(t, config) for t in split_rules(fail_on)]
    for rule in rules:
        if track and isinstance(rule, Rule) and rule.target.is_param:
            raise _fail(rule.text, "a --track run estimates no parameters; gate residual "
                                   "statistics instead, e.g. gnss.whitened_rms>2")
    if reference is not None:
        ref = load_reference(reference)
        rules += [parse_drift(t, config, ref, str(reference)) for t in split_rules(max_drift)]
    return rules


def split_rules(items: Sequence[str]) -> list[str]:
    """Split comma-separated rules (commas inside ``[..]`` indices stay), dropping blanks."""
    return [part.strip() for item in items for part in _COMMA.split(item) if part.strip()]


# ----------------------------------------------------------------------------- evaluation


def _elements(value: Any, index: tuple[int, ...] | None) -> tuple[float, ...]:
    """Return the selected element (or every element) of a scalar/vector/matrix as floats."""
    arr = np.asarray(value, dtype=np.float64)
    if index is not None:
        if arr.ndim == 2 and len(index) == 1:
            index = divmod(index[0], arr.shape[1])
        arr = np.asarray(arr[index])
    return tuple(float(x) for x in arr.reshape(-1))


def _element_labels(t: Target, n: int) -> list[str]:
    """Return a label per checked element (``[i]`` appended when a whole vector is checked)."""
    if t.index is not None or n == 1:
        return [t.label]
    base = f"{t.sensor}.{t.field}"
    attr = ".sigma" if t.attr == "sigma" else ""
    return [f"{base}[{i}]{attr}" for i in range(n)]


def _read_target(t: Target, outputs: Mapping[str, Any]) -> tuple[float, ...]:
    """Return the target's number(s) from a log's outputs (KeyError naming what is missing)."""
    if t.is_param:
        cal = outputs.get("calibration") or {}
        entry = (cal.get("sensors") or {}).get(t.sensor, {}).get(t.field)
        if not isinstance(entry, dict) or entry.get(t.attr) is None:
            raise KeyError(f"calibration.yaml has no sensors.{t.sensor}.{t.field}.{t.attr}")
        return _elements(entry[t.attr], t.index)
    res = residual_sensors(outputs.get("residuals") or {}).get(t.sensor)
    if res is None:
        raise KeyError(f"residuals.json has no sensor {t.sensor!r}")
    if t.component is not None:
        comps = res.get("components") or {}
        res = comps.get(t.component)
        if res is None:
            raise KeyError(f"residuals.json has no component {t.component!r} of {t.sensor} "
                           f"(it has {', '.join(comps) or 'none'})")
    if res.get(t.field) is None:
        raise KeyError(f"residuals.json has no {t.field!r} for {t.label}")
    return (float(res[t.field]),)


def residual_sensors(doc: Mapping[str, Any]) -> dict[str, Any]:
    """Return residuals.json's per-sensor mapping (whether or not it sits under ``sensors:``)."""
    inner = doc.get("sensors")
    return dict(inner) if isinstance(inner, dict) else {
        k: v for k, v in doc.items() if isinstance(v, dict)}


def _check_rule(rule: Rule, log: str, outputs: Mapping[str, Any]) -> GateResult:
    """Evaluate a ``--fail-on`` rule on one log."""
    try:
        values = _read_target(rule.target, outputs)
    except KeyError as err:
        return GateResult(log, rule.name, False, None, f"{rule.name}: {err.args[0]}")
    labels = _element_labels(rule.target, len(values))
    hits = [(lab, v) for lab, v in zip(labels, values, strict=True)
            if not math.isfinite(v) or OPS[rule.op](v, rule.threshold)]
    if hits:
        lab, v = hits[0]
        return GateResult(log, rule.name, False, v,
                          f"{lab} = {v:.6g} {rule.op} {rule.threshold:g}")
    pick = max if rule.op in (">", ">=") else min
    i = values.index(pick(values))
    return GateResult(log, rule.name, True, values[i],
                      f"{labels[i]} = {values[i]:.6g} (fails when {rule.op} {rule.threshold:g})")


def _drift_of(d: Drift, i: int, est: float, sig: float | None) -> tuple[float, str]:
    """Return one element's drift in the rule's unit and how it reads."""
    diff = abs(est - d.reference[i])
    if d.unit == "%":
        return 100.0 * diff / abs(d.reference[i]), "%"
    if d.unit == "sigma":
        rs = d.reference_sigma[i] if d.reference_sigma is not None else 0.0
        combined = math.hypot(sig or 0.0, rs)
        return (diff / combined if combined > 0 else math.inf), " sigma"
    return diff, ""


def _check_drift(d: Drift, log: str, outputs: Mapping[str, Any]) -> GateResult:
    """Evaluate a ``--max-drift`` rule on one log."""
    t = d.target
    try:
        est = _read_target(t, outputs)
        sig_t = Target(t.sensor, t.field, t.index, "sigma")
        sig: tuple[float | None, ...]
        try:
            sig = _read_target(sig_t, outputs)
        except KeyError:
            sig = (None,) * len(est)
    except KeyError as err:
        return GateResult(log, d.name, False, None, f"{d.name}: {err.args[0]}")
    if len(est) != len(d.reference):
        return GateResult(log, d.name, False, None,
                          f"{d.name}: {len(est)} element(s) in the estimate, "
                          f"{len(d.reference)} in the reference")
    labels = _element_labels(t, len(est))
    worst: tuple[float, int, str] = (-1.0, 0, "")
    for i, (e, s) in enumerate(zip(est, sig, strict=True)):
        drift, unit = _drift_of(d, i, e, s)
        if not math.isfinite(drift) or drift > worst[0]:
            worst = (drift, i, unit)
        if not math.isfinite(drift):
            break
    drift, i, unit = worst
    passed = math.isfinite(drift) and drift <= d.limit
    verdict = "≤" if passed else ">"
    return GateResult(log, d.name, passed, drift,
                      f"{labels[i]} = {est[i]:.6g} vs reference {d.reference[i]:.6g}: drift "
                      f"{drift:.3g}{unit} {verdict} {d.limit:g}{unit}")


def check(rules: Sequence[Rule | Drift], log: str, outputs: Mapping[str, Any]
          ) -> list[GateResult]:
    """Evaluate every rule on one log's outputs (``calibration`` and ``residuals`` documents)."""
    return [_check_rule(r, log, outputs) if isinstance(r, Rule) else _check_drift(r, log, outputs)
            for r in rules]
