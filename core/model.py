"""The identified (or true) discrete-time state-space model and its JSON form ``servoid.model/1``.

``x(k+1) = A x(k) + B u(k)``, ``y(k) = C x(k) + D u(k)``; ``A (n,n)``, ``B (n,n_u)``, ``C (n_y,n)``,
``D (n_y,n_u)``, sample period ``ts`` [s].
"""

from __future__ import annotations

import json
import math
import weakref
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

import numpy as np

from servoid.core.errors import DataShapeError
from servoid.core.signals import as_seconds
from servoid.core.statespace import frequency_response

Status = Literal["ok", "insufficient_excitation", "not_persistently_exciting", "output_not_excited",
                 "reference_not_exogenous", "insufficient_data", "segments_too_short", "uncertain",
                 "ill_conditioned", "error"]
#: Every status; only ``ok`` means "use this model" (the meaning of each: docs/contracts.md).
STATUSES: tuple[str, ...] = ("ok", "insufficient_excitation", "not_persistently_exciting", "output_not_excited",
                             "reference_not_exogenous", "insufficient_data", "segments_too_short", "uncertain",
                             "ill_conditioned", "error")
SCHEMA = "servoid.model/1"


def _floats(value) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, slots=True)
class Candidate:
    """One structure tried by the automatic selection: held-out score (relative squared error, lower
    is better; ``inf`` when the fit failed); ``close``: within one standard error of the best, so that the
    data cannot tell it from the chosen one (the band spans it, also where the structure is reused)."""

    horizon: int
    order: int
    score: float
    close: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {"horizon": self.horizon, "order": self.order,
                "score": self.score if np.isfinite(self.score) else None, "close": self.close}


@dataclass(frozen=True, slots=True)
class Structure:
    """How the horizon and order were chosen: ``selection`` is ``holdout`` (from the data) or ``fixed``."""

    horizon: int
    order: int
    selection: str
    candidates: tuple[Candidate, ...] = ()
    reason: str = ""
    _json: str | None = field(default=None, init=False, repr=False, compare=False)  # Model.to_json's cache

    def to_dict(self) -> dict[str, Any]:
        return {"horizon": self.horizon, "order": self.order, "selection": self.selection,
                "candidates": [c.to_dict() for c in self.candidates], "reason": self.reason}

    @classmethod
    def from_dict(cls, obj: dict[str, Any]) -> "Structure":
        cands = tuple(Candidate(int(c["horizon"]), int(c["order"]),
                                float("inf") if c.get("score") is None else float(c["score"]), bool(c.get("close")))
                      for c in obj.get("candidates") or ())
        return cls(int(obj["horizon"]), int(obj["order"]), str(obj.get("selection", "")), cands,
                   str(obj.get("reason", "")))


@dataclass(frozen=True, slots=True, eq=False)
class Band:
    """The 95 % band of the frequency response and the spread of the poles (docs/trust.md).

    Arrays ``(F, n_y, n_u)``: magnitude [dB] and phase [deg] of the model and the band's lower and
    upper bounds at ``freq_hz`` (log-spaced up to Nyquist); ``poles_std (n, 2)`` — standard
    deviations of the real and imaginary parts of each pole, in the order of :meth:`Model.poles`;
    ``width_db`` / ``width_deg`` — median half-widths over the frequencies where the model's gain is
    within 40 dB of its peak; ``replicates`` — block replicates behind the band; ``relative_se`` — the
    jackknife standard error of the whole response relative to its size, in the norm the frequency-response
    error is measured in (docs/trust.md §4, "The response as a whole"; NaN: a band from before it was measured).
    """

    level: float
    method: str
    freq_hz: np.ndarray
    mag_db: np.ndarray
    mag_db_lo: np.ndarray
    mag_db_hi: np.ndarray
    phase_deg: np.ndarray
    phase_deg_lo: np.ndarray
    phase_deg_hi: np.ndarray
    poles_std: np.ndarray
    width_db: float
    width_deg: float
    replicates: int
    relative_se: float = math.nan
    _json: str | None = field(default=None, init=False, repr=False, compare=False)  # Model.to_json's cache

    def __post_init__(self) -> None:
        for name in ("freq_hz", "mag_db", "mag_db_lo", "mag_db_hi", "phase_deg", "phase_deg_lo", "phase_deg_hi",
                     "poles_std"):
            object.__setattr__(self, name, _floats(getattr(self, name)))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"level": self.level, "method": self.method}
        for name in ("freq_hz", "mag_db", "mag_db_lo", "mag_db_hi", "phase_deg", "phase_deg_lo", "phase_deg_hi",
                     "poles_std"):
            out[name] = np.round(getattr(self, name), 6).tolist()
        # NaN (no frequency judged, or a band from before relative_se): strict JSON has no NaN
        out.update(width_db=_finite_or_none(self.width_db), width_deg=_finite_or_none(self.width_deg),
                   replicates=self.replicates, relative_se=_finite_or_none(self.relative_se))
        return out

    @classmethod
    def from_dict(cls, obj: dict[str, Any]) -> "Band":
        arrays = {k: obj[k] for k in ("freq_hz", "mag_db", "mag_db_lo", "mag_db_hi", "phase_deg", "phase_deg_lo",
                                      "phase_deg_hi")}
        poles_std = np.array(obj.get("poles_std") or [], dtype=float).reshape(-1, 2)
        return cls(float(obj["level"]), str(obj.get("method", "")), **arrays, poles_std=poles_std,
                   width_db=_float_or_nan(obj.get("width_db")), width_deg=_float_or_nan(obj.get("width_deg")),
                   replicates=int(obj.get("replicates", 0)), relative_se=_float_or_nan(obj.get("relative_se")))


def _finite_or_none(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def _float_or_nan(x) -> float:
    return float("nan") if x is None else float(x)


@dataclass(frozen=True, slots=True)
class Estimate:
    """A value with its interval: ``lo``/``hi`` bound the ``level`` interval (NaN when not computed)."""

    value: float
    lo: float = float("nan")
    hi: float = float("nan")
    unit: str = ""
    description: str = ""

    def to_dict(self) -> dict[str, Any]:
        out = {"value": _finite_or_none(self.value), "unit": self.unit,
               "lo": _finite_or_none(self.lo), "hi": _finite_or_none(self.hi)}
        if self.description:
            out["description"] = self.description
        return out

    @classmethod
    def from_dict(cls, obj: dict[str, Any]) -> "Estimate":
        return cls(_float_or_nan(obj.get("value")), _float_or_nan(obj.get("lo")), _float_or_nan(obj.get("hi")),
                   str(obj.get("unit", "")), str(obj.get("description", "")))

    def plus_minus(self) -> float:
        """Half the interval's width (NaN when there is none)."""
        return (self.hi - self.lo) / 2

    def undetermined(self) -> bool:
        """The interval is too wide for any digit of the value to mean anything: a positive interval over more
        than two decades, or else both bounds over 100 × |value| away from zero (the replicates disagree on what
        this is). A value of exactly 0 (a delay at its bound) has no scale to be undetermined against."""
        if not (math.isfinite(self.lo) and math.isfinite(self.hi)):
            return False
        if self.lo > 0:
            return self.hi > 100 * self.lo
        return self.value != 0 and min(abs(self.lo), abs(self.hi)) > 100 * abs(self.value)

    def describe(self) -> str:
        """``7.5 [6.2, 8.8] ms``: seconds under 1 s in ms, the interval when there is one (``(undetermined:
        [lo, hi])`` after the unit when the interval says nothing, :meth:`undetermined`)."""
        scale, unit = (1e3, "ms") if self.unit == "s" and abs(self.value) < 1 else (1.0, self.unit)
        text = f"{self.value * scale:.3g}"
        bounds, wide = f"[{self.lo * scale:.3g}, {self.hi * scale:.3g}]", self.undetermined()
        if math.isfinite(self.lo) and math.isfinite(self.hi) and not wide:
            text += f" {bounds}"
        text = text if unit in ("", "-") else f"{text} {unit}"
        return f"{text} (undetermined: {bounds})" if wide else text


#: Statuses of a physical fit; only ``ok`` means "use these parameters".
PHYSICAL_STATUSES = ("ok", "poor_fit", "uncertain", "not_identified", "failed")


@dataclass(frozen=True, slots=True, eq=False)
class Physical:
    """Physical parameters of a template fitted to the identified model (docs/physical.md).

    params : every parameter in the template's order (fixed ones have ``lo == hi == value``)
    holdout_fit_pct : the template's out-of-sample fit, on the same held-out folds as the model's
    residual : the template's relative frequency-response misfit to the model
    reason : why this template (``auto``) or that it was asked for; ``candidates`` — every template
        tried with its held-out fit (``auto``); ``at_limit`` — parameters at the edge of what the window
        resolves (an integrator fitted as a very slow lag, …); ``inside_band_pct`` — where the template's
        response lies inside the model's band [% of the judged frequencies]
    """

    template: str
    status: str
    params: dict[str, Estimate]
    holdout_fit_pct: float = float("nan")
    residual: float = float("nan")
    level: float = 0.95
    message: str = ""
    reason: str = ""
    candidates: tuple[tuple[str, float], ...] = ()
    fixed: tuple[str, ...] = ()
    at_limit: tuple[str, ...] = ()
    inside_band_pct: float = float("nan")
    _json: str | None = field(default=None, init=False, repr=False, compare=False)  # Model.to_json's cache

    def __post_init__(self) -> None:
        if self.status not in PHYSICAL_STATUSES:
            raise DataShapeError(f"physical status must be one of {PHYSICAL_STATUSES}, got {self.status!r}")

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"template": self.template, "status": self.status,
                               "holdout_fit_pct": _finite_or_none(self.holdout_fit_pct),
                               "residual": _finite_or_none(self.residual), "level": self.level,
                               "inside_band_pct": _finite_or_none(self.inside_band_pct),
                               "params": {k: v.to_dict() for k, v in self.params.items()}}
        if self.fixed:
            out["fixed"] = list(self.fixed)
        if self.at_limit:
            out["at_limit"] = list(self.at_limit)
        if self.message:
            out["message"] = self.message
        if self.reason:
            out["reason"] = self.reason
        if self.candidates:
            out["candidates"] = [{"template": t, "holdout_fit_pct": _finite_or_none(f)} for t, f in self.candidates]
        return out

    @classmethod
    def from_dict(cls, obj: dict[str, Any]) -> "Physical":
        return cls(str(obj["template"]), str(obj["status"]),
                   {str(k): Estimate.from_dict(v) for k, v in (obj.get("params") or {}).items()},
                   _float_or_nan(obj.get("holdout_fit_pct")), _float_or_nan(obj.get("residual")),
                   float(obj.get("level", 0.95)), str(obj.get("message", "")), str(obj.get("reason", "")),
                   tuple((str(c["template"]), _float_or_nan(c.get("holdout_fit_pct")))
                         for c in obj.get("candidates") or ()),
                   tuple(str(x) for x in obj.get("fixed") or ()), tuple(str(x) for x in obj.get("at_limit") or ()),
                   _float_or_nan(obj.get("inside_band_pct")))


@dataclass(frozen=True, slots=True)
class Characteristics:
    """What any model means in the time a user thinks in (docs/physical.md, "Bandwidth and delay").

    bandwidth_hz : where the gain falls 3 dB below its low-frequency level — of ``s^k G`` when the model
        integrates ``k`` times (an integrator's gain never has a low-frequency level)
    phase_delay_s : ``−phase / (2π f)`` at ``at_hz`` (the bandwidth), integrators' −90° each removed
    """

    bandwidth_hz: Estimate
    phase_delay_s: Estimate
    at_hz: float
    integrators: int
    channel: tuple[int, int] = (0, 0)
    _json: str | None = field(default=None, init=False, repr=False, compare=False)  # Model.to_json's cache

    def to_dict(self) -> dict[str, Any]:
        return {"bandwidth_hz": self.bandwidth_hz.to_dict(), "phase_delay_s": self.phase_delay_s.to_dict(),
                "at_hz": _finite_or_none(self.at_hz), "integrators": self.integrators,
                "channel": [self.channel[0] + 1, self.channel[1] + 1]}

    @classmethod
    def from_dict(cls, obj: dict[str, Any]) -> "Characteristics":
        ch = obj.get("channel") or [1, 1]
        return cls(Estimate.from_dict(obj["bandwidth_hz"]), Estimate.from_dict(obj["phase_delay_s"]),
                   _float_or_nan(obj.get("at_hz")), int(obj.get("integrators", 0)), (int(ch[0]) - 1, int(ch[1]) - 1))


def _matrix(value, name: str, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    arr = value if _frozen_floats(value) else np.array(value, dtype=np.float64)
    if arr.size == 0 and arr.ndim != 2:
        arr = arr.reshape(rows or 0, cols or 0)
    if arr.ndim != 2:
        raise DataShapeError(f"{name}: expected a 2-D matrix, got shape {arr.shape}")
    if (rows is not None and arr.shape[0] != rows) or (cols is not None and arr.shape[1] != cols):
        raise DataShapeError(f"{name}: expected shape ({rows}, {cols}), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise DataShapeError(f"{name}: contains NaN or infinite values")
    arr.setflags(write=False)
    return arr


def _frozen_floats(value) -> bool:
    """Whether ``value`` is a float64 array nothing can change (read-only and owning its data): a model made from
    another (``replace``: a tracked update, a verdict) keeps its arrays instead of copying them, and with them the
    JSON text :func:`_matrix_text` made of them."""
    return (isinstance(value, np.ndarray) and value.dtype == np.float64 and not value.flags.writeable
            and value.base is None)


@dataclass(frozen=True, slots=True, eq=False)
class Model:
    """A discrete-time LTI model with its identification diagnostics.

    A model whose ``status`` is not ``"ok"`` has empty matrices (order 0) and a ``message``.

    Attributes
    ----------
    a, b, c, d : state-space matrices (see module docstring)
    ts : float — sample period [s]
    method : str — identification method (``"corr"``, ``"moesp"``, … or ``"truth"``)
    status : one of :data:`STATUSES`
    singular_values : (k,) float64 — all singular values used for order selection
    order_selection : str — ``"fixed"`` or how ``auto`` chose the order
    fit : dict — e.g. ``{"correlation_fit_pct": 97.1}``
    message : str — human-readable detail (always set when status is not ok)
    info : dict — extra JSON-serialisable diagnostics (lag window, condition numbers, …)
    structure : how horizon and order were chosen (:class:`Structure`), when known
    uncertainty : the frequency-response band and pole spread (:class:`Band`), when computed
    physical : physical parameters of a template (:class:`Physical`), when asked for
    characteristics : bandwidth and phase delay per SISO channel (:class:`Characteristics`), when computed
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    ts: float
    method: str = "corr"
    status: Status = "ok"
    singular_values: np.ndarray = field(default_factory=lambda: np.zeros(0))
    order_selection: str = "fixed"
    fit: dict[str, float] = field(default_factory=dict)
    message: str = ""
    info: dict[str, Any] = field(default_factory=dict)
    structure: Structure | None = None
    uncertainty: Band | None = None
    physical: Physical | None = None
    characteristics: tuple[Characteristics, ...] = ()

    def __post_init__(self) -> None:
        a = _matrix(self.a, "a")
        n = a.shape[0]
        if a.shape[1] != n:
            raise DataShapeError(f"a: must be square, got {a.shape}")
        b = _matrix(self.b, "b", rows=n)
        c = _matrix(self.c, "c", cols=n)
        d = _matrix(self.d, "d", rows=c.shape[0], cols=b.shape[1])
        ts = as_seconds(self.ts, "ts")
        if self.status not in STATUSES:
            raise DataShapeError(f"status must be one of {STATUSES}, got {self.status!r}")
        sv = self.singular_values
        if not (_frozen_floats(sv) and sv.ndim == 1):
            sv = np.array(np.ravel(sv), dtype=np.float64)  # a copy owning its data: _frozen_floats
            sv.setflags(write=False)
        for name, value in (("a", a), ("b", b), ("c", c), ("d", d), ("ts", ts), ("singular_values", sv)):
            object.__setattr__(self, name, value)

    def __reduce__(self):
        """Pickled (the judge process sends its models back) by its fields and made again by the constructor: the
        arrays arrive writable, and only read-only ones are shared by the models made from it
        (:func:`_frozen_floats`)."""
        return Model, tuple(getattr(self, f.name) for f in fields(Model))

    @classmethod
    def failed(cls, status: Status, message: str, *, ts: float, n_u: int, n_y: int, method: str,
               singular_values=(), info: dict | None = None, structure: Structure | None = None) -> "Model":
        """A model that carries only a non-ok status and why."""
        if status == "ok":
            raise ValueError("failed() needs a non-ok status")
        return cls(np.zeros((0, 0)), np.zeros((0, n_u)), np.zeros((n_y, 0)), np.zeros((n_y, n_u)), ts,
                   method=method, status=status, singular_values=np.asarray(singular_values),
                   message=message, info=dict(info or {}), structure=structure)

    def rejected(self, status: Status, message: str) -> "Model":
        """This model, kept for inspection, with a non-ok status and why (consumers act on ``status``)."""
        if status == "ok":
            raise ValueError("rejected() needs a non-ok status")
        return replace(self, status=status, message=message)

    @property
    def order(self) -> int:
        return self.a.shape[0]

    @property
    def n_u(self) -> int:
        return self.b.shape[1]

    @property
    def n_y(self) -> int:
        return self.c.shape[0]

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def poles(self) -> np.ndarray:
        """Discrete-time poles (eigenvalues of ``A``), complex, sorted by angle then magnitude."""
        p = np.linalg.eigvals(self.a) if self.order else np.zeros(0, complex)
        return p[np.lexsort((np.abs(p), np.abs(np.angle(p))))]

    def frequency_response(self, freqs_hz) -> np.ndarray:
        """``G(e^{jωts})`` at ``freqs_hz`` [Hz]; shape ``(n_freq, n_y, n_u)`` complex."""
        return frequency_response(self.a, self.b, self.c, self.d, self.ts, freqs_hz)

    def with_(self, **changes) -> "Model":
        """A copy with some fields replaced (e.g. ``fit`` or ``info``)."""
        return replace(self, **changes)

    # --- JSON -------------------------------------------------------------------------------
    def to_dict(self, **context) -> dict[str, Any]:
        """The ``servoid.model/1`` object; ``context`` adds ``vehicle``, ``actuator``, ``window``."""
        out = self._small_dict(context)
        for name, build in self._large_parts():
            out[name] = build()
        if self.info:
            out["info"] = out.pop("info")  # after the large parts, as before them
        return out

    def _small_dict(self, context: dict[str, Any], *, matrices: bool = True) -> dict[str, Any]:
        """The object without its large parts; ``matrices=False``: ``null`` in place of the matrices, poles and
        singular values (:meth:`to_json` puts their cached text there)."""
        out: dict[str, Any] = {"schema": SCHEMA, "method": self.method, "status": self.status, "order": self.order,
                               "ts": self.ts}
        out.update(self._matrix_dict() if matrices else dict.fromkeys(_MATRIX_KEYS))
        out["fit"] = dict(self.fit)
        out.update({k: v for k, v in context.items() if v is not None})
        if self.message or self.status != "ok":
            out["message"] = self.message
        out["order_selection"] = self.order_selection
        if self.info:
            out["info"] = self.info
        return out

    def _matrix_dict(self) -> dict[str, Any]:
        return {"a": self.a.tolist(), "b": self.b.tolist(), "c": self.c.tolist(), "d": self.d.tolist(),
                "poles": [[float(p.real), float(p.imag)] for p in self.poles()],
                "singular_values": self.singular_values.tolist()}

    def _large_parts(self) -> list[tuple[str, Any]]:
        """``(JSON key, builder)`` of the large immutable parts present (:meth:`to_json` caches their text)."""
        parts = []
        if self.structure is not None:
            parts.append(("structure", self.structure.to_dict))
        if self.uncertainty is not None:
            parts.append(("uncertainty", self.uncertainty.to_dict))
        if self.physical is not None:
            parts.append(("physical", self.physical.to_dict))
        if self.characteristics:
            parts.append(("characteristics", lambda: [c.to_dict() for c in self.characteristics]))
        return parts

    def _part_texts(self) -> list[tuple[str, str]]:
        """``(JSON key, JSON text)`` of each large part present, the text made once per part object and kept on it."""
        return [(name, f"[{', '.join(_cached_json(c) for c in self.characteristics)}]" if name == "characteristics"
                 else _cached_json(getattr(self, name))) for name, _ in self._large_parts()]

    def with_json_parts(self) -> "Model":
        """``self``, the JSON text of its large parts made now: the service's judge process does this, so that the
        worker publishing the model only writes the small ones (they travel with the model, being its fields)."""
        self._part_texts()
        return self

    def to_json(self, **context) -> str:
        """:func:`model_json` of :meth:`to_dict`, what does not change between a judgement and the updates tracking
        it serialised once: the large immutable parts (structure, band, physical) once per object, the matrices
        and poles once per set of arrays (:func:`_matrix_text`: a tracked model shares its judgement's). A service
        publishing every second so writes them once per judgement (the same JSON object as :meth:`to_dict`'s;
        only the key order of the large parts differs)."""
        text = model_json(self._small_dict(context, matrices=False)).replace(_MATRIX_NULLS, _matrix_text(self), 1)
        parts = [f"{json.dumps(name)}: {part}" for name, part in self._part_texts()]
        return f"{text[:-1]}, {', '.join(parts)}}}" if parts else text

    @classmethod
    def from_dict(cls, obj: dict[str, Any]) -> "Model":
        """Parse a ``servoid.model/1`` object (extra fields are ignored)."""
        if not isinstance(obj, dict) or obj.get("schema") != SCHEMA:
            raise DataShapeError(f"not a {SCHEMA} object (schema={obj.get('schema') if isinstance(obj, dict) else None!r})")
        try:
            n_u = len(obj["b"][0]) if obj["b"] else len(obj["d"][0]) if obj["d"] else 0
            n_y = len(obj["c"]) if obj["c"] else len(obj["d"])
            a = np.array(obj["a"], dtype=float).reshape(len(obj["a"]), len(obj["a"]))
            b = np.array(obj["b"], dtype=float).reshape(a.shape[0], n_u)
            c = np.array(obj["c"], dtype=float).reshape(n_y, a.shape[0])
            d = np.array(obj["d"], dtype=float).reshape(n_y, n_u)
            return cls(a, b, c, d, float(obj["ts"]), method=str(obj.get("method", "")),
                       status=obj.get("status", "ok"), singular_values=obj.get("singular_values", []),
                       order_selection=str(obj.get("order_selection", "fixed")),
                       fit={k: float(v) for k, v in (obj.get("fit") or {}).items()},
                       message=str(obj.get("message", "")), info=dict(obj.get("info") or {}),
                       structure=Structure.from_dict(obj["structure"]) if obj.get("structure") else None,
                       uncertainty=Band.from_dict(obj["uncertainty"]) if obj.get("uncertainty") else None,
                       physical=Physical.from_dict(obj["physical"]) if obj.get("physical") else None,
                       characteristics=tuple(Characteristics.from_dict(c) for c in obj.get("characteristics") or ()))
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            if isinstance(exc, DataShapeError):
                raise
            raise DataShapeError(f"malformed {SCHEMA} object: {exc!r}") from None

    @classmethod
    def from_json(cls, text: str) -> "Model":
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as exc:
            raise DataShapeError(f"model JSON does not parse: {exc}") from None
        return cls.from_dict(obj)


_MATRIX_KEYS = ("a", "b", "c", "d", "poles", "singular_values")
#: The placeholders as ``json.dumps`` writes them in :meth:`Model.to_json`'s small object (a quote inside a
#: string value is escaped, so only the object's own keys match).
_MATRIX_NULLS = ", ".join(f'"{k}": null' for k in _MATRIX_KEYS)
#: The JSON text of the matrices of the models alive, by the identity of their ``A``: an entry holds ``A`` weakly and
#: goes with it (so an id in the table is always its array's); ``b``, ``c``, ``d`` and the singular values are
#: checked too, a model may share ``A`` alone.
_MATRIX_TEXTS: dict[int, tuple[weakref.ref, tuple[np.ndarray, ...], str]] = {}


def _matrix_text(model: Model) -> str:
    """``"a": …, "b": …, "c": …, "d": …, "poles": …, "singular_values": …`` of ``model``, made once per set of
    arrays."""
    key, others = id(model.a), (model.b, model.c, model.d, model.singular_values)
    hit = _MATRIX_TEXTS.get(key)
    if hit is not None and hit[0]() is model.a and all(x is y for x, y in zip(hit[1], others)):
        return hit[2]
    text = json.dumps(model._matrix_dict(), allow_nan=False)[1:-1]
    _MATRIX_TEXTS[key] = (weakref.ref(model.a, lambda _, key=key: _MATRIX_TEXTS.pop(key, None)), others, text)
    return text


def _cached_json(part: "Structure | Band | Physical | Characteristics") -> str:
    """The JSON text of an immutable part, made once and kept on it."""
    text = part._json
    if text is None:
        text = json.dumps(part.to_dict(), allow_nan=False)
        object.__setattr__(part, "_json", text)
    return text


def model_json(obj: dict[str, Any]) -> str:
    """JSON text of a ``servoid.model/1`` object (strict JSON: no NaN or infinity).

    A non-finite diagnostic never makes a model unwritable: non-finite ``fit`` entries are dropped,
    and ``info`` (free-form diagnostics) goes when it holds one. Anything else that is not finite
    (matrices, poles) is an error, since a model must not be published with such values.
    """
    try:
        return json.dumps(obj, allow_nan=False)
    except ValueError:
        obj = {**obj, "fit": {k: v for k, v in obj.get("fit", {}).items() if math.isfinite(v)}}
        obj.pop("info", None)
        return json.dumps(obj, allow_nan=False)
