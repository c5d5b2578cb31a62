"""Controllers and params files in TOML.

A params file for a task can be as small as one line, ``P = [[...], ...]`` (rows in the task's
vector order, columns in its scalar order). It may also override ``gain``, ``speed_rule`` and
``max_speed_mps``, or declare a whole new controller (``scalars`` + ``vectors`` + ``P``)::

    gain = 10.0
    speed_rule = "clip"          # or "renormalise"
    max_speed_mps = 5.0
    scalars = [
      { name = "proximity", of = "nn_distance", gain = 10.0, power = -1.0 },
      { name = "bias", of = "one" },
    ]
    vectors = [ { name = "to_goal", of = "goal_unit" }, { name = "dodge", of = "nn_unit", perp = true } ]
    [P]                          # named rows (vectors) and columns (scalars); omitted entries are 0
    to_goal = { bias = 0.8 }
    dodge = { proximity = 0.1 }

A ``[meta]`` table is free-form (the tuner writes the cost and seed there). Any other key is an
error that names the file and key and suggests the closest valid one.
"""

from __future__ import annotations

import math
import numbers
import re
import tomllib
from pathlib import Path
from typing import Any

from .controller import Controller, ScalarSpec, VectorSpec, as_matrix, scalar_measure, vector_measure
from .errors import ConfigError, did_you_mean, unknown

TOP_KEYS = ("gain", "speed_rule", "max_speed_mps", "scalars", "vectors", "P", "meta")
SCALAR_KEYS = ("name", "of", "gain", "scale", "power")
VECTOR_KEYS = ("name", "of", "perp")
NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a ConfigError naming the file on any problem."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror or e})") from None
    return parse_toml(text, str(path))


def parse_toml(text: str, where: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{where}: invalid TOML: {e}") from None


def check_keys(table: dict, allowed, where: str) -> None:
    """Raise for the first key of ``table`` not in ``allowed``, with a suggestion."""
    for key in table:
        if key not in allowed:
            raise ConfigError(f"{where}: unknown key '{key}'{did_you_mean(key, allowed)}")


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where}: must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{where}: {value} is not a finite number")
    return float(value)


def _name(value, where: str) -> str:
    if not isinstance(value, str) or not NAME_RE.match(value):
        raise ConfigError(f"{where}: a name must be an identifier (letters, digits, _), got {value!r}")
    return value


def _scalar(d, where: str) -> ScalarSpec:
    if not isinstance(d, dict):
        raise ConfigError(f'{where}: must be a table like {{ name = "bias", of = "one" }}')
    check_keys(d, SCALAR_KEYS, where)
    if "of" not in d:
        raise ConfigError(f"{where}: missing 'of' (the measurement, or a list of them to multiply)")
    raw = d["of"] if isinstance(d["of"], list) else [d["of"]]
    of = tuple(_name(o, f"{where}.of") for o in raw)
    for o in of:
        scalar_measure(o, where=f"{where}.of")
    kw = {k: _number(d[k], f"{where}.{k}") for k in ("gain", "scale", "power") if k in d}
    return ScalarSpec(name=_name(d.get("name", "_".join(of)), f"{where}.name"), of=of, **kw)


def _vector(d, where: str) -> VectorSpec:
    if not isinstance(d, dict):
        raise ConfigError(f'{where}: must be a table like {{ name = "to_goal", of = "goal_unit" }}')
    check_keys(d, VECTOR_KEYS, where)
    if "of" not in d:
        raise ConfigError(f"{where}: missing 'of' (the vector measurement)")
    of = _name(d["of"], f"{where}.of")
    vector_measure(of, where=f"{where}.of")
    is_perp = d.get("perp", False)
    if not isinstance(is_perp, bool):
        raise ConfigError(f"{where}.perp: must be true or false")
    default = f"{of}_perp" if is_perp else of
    return VectorSpec(name=_name(d.get("name", default), f"{where}.name"), of=of, perp=is_perp)


def _matrix(P, rows: list[str], cols: list[str], where: str) -> tuple[tuple[float, ...], ...]:
    """P from a list of rows or a table of named rows (each a table of named columns)."""
    if isinstance(P, dict):
        out = [[0.0] * len(cols) for _ in rows]
        for r, row in P.items():
            if r not in rows:
                raise unknown("row (vector)", r, rows, f"{where}")
            if not isinstance(row, dict):
                raise ConfigError(f"{where}.{r}: must be a table of scalar = value")
            for c, value in row.items():
                if c not in cols:
                    raise unknown("column (scalar)", c, cols, f"{where}.{r}")
                out[rows.index(r)][cols.index(c)] = _number(value, f"{where}.{r}.{c}")
        return as_matrix(out, (len(rows), len(cols)), where)
    return as_matrix(P, (len(rows), len(cols)), where)


def controller_from_dict(d: dict, base: Controller | None = None, where: str = "params") -> Controller:
    """Build a controller from a parsed params table, over ``base`` (a task's preset) if given."""
    check_keys(d, TOP_KEYS, where)
    if base is None and not ("scalars" in d and "vectors" in d and "P" in d):
        raise ConfigError(f"{where}: a controller needs 'scalars', 'vectors' and 'P'")
    if ("scalars" in d or "vectors" in d) and "P" not in d:
        raise ConfigError(f"{where}: declaring scalars or vectors changes P's shape, so give 'P' too")
    for key in ("scalars", "vectors"):
        if key in d and not isinstance(d[key], list):
            raise ConfigError(f"{where}.{key}: must be a list of tables")
    scalars = (
        tuple(_scalar(s, f"{where}.scalars[{i}]") for i, s in enumerate(d["scalars"]))
        if "scalars" in d or base is None
        else base.scalars
    )
    vectors = (
        tuple(_vector(v, f"{where}.vectors[{i}]") for i, v in enumerate(d["vectors"]))
        if "vectors" in d or base is None
        else base.vectors
    )
    rows, cols = [v.name for v in vectors], [s.name for s in scalars]
    P = _matrix(d["P"], rows, cols, f"{where}: P") if "P" in d or base is None else base.P
    speed_rule = d.get("speed_rule", base.speed_rule if base else "clip")
    if not isinstance(speed_rule, str):
        raise ConfigError(f'{where}.speed_rule: must be "clip" or "renormalise"')
    try:
        return Controller(
            scalars=scalars,
            vectors=vectors,
            P=P,
            gain=_number(d["gain"], f"{where}.gain") if "gain" in d else (base.gain if base else 1.0),
            speed_rule=speed_rule,  # type: ignore[arg-type]  # validated by Controller
            max_speed_mps=(
                _number(d["max_speed_mps"], f"{where}.max_speed_mps")
                if "max_speed_mps" in d
                else (base.max_speed_mps if base else 1.0)
            ),
        )
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None


def load_controller(path: str | Path, base: Controller | None = None) -> Controller:
    """Read a params / controller TOML file (over a task's preset ``base``)."""
    return controller_from_dict(read_toml(path), base, where=str(path))


def _fmt(x: float) -> str:
    x = float(x)
    return repr(int(x)) + ".0" if x.is_integer() and abs(x) < 1e15 else repr(x)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, numbers.Real):  # numpy's numbers too
        return str(int(v)) if isinstance(v, numbers.Integral) else _fmt(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps_P(P) -> str:
    """The one-line params form: ``P = [[...], ...]``."""
    return "P = [" + ", ".join("[" + ", ".join(_fmt(x) for x in row) + "]" for row in P) + "]\n"


def dumps_controller(c: Controller, meta: dict | None = None) -> str:
    """A complete, self-describing controller file with named rows and columns (lossless)."""
    lines = [
        f"gain = {_fmt(c.gain)}",
        f'speed_rule = "{c.speed_rule}"',
        f"max_speed_mps = {_fmt(c.max_speed_mps)}",
        "scalars = [",
    ]
    for s in c.scalars:
        of = _toml_value(list(s.of)) if len(s.of) > 1 else _toml_value(s.of[0])
        extra = "".join(f", {k} = {_fmt(getattr(s, k))}" for k in ("gain", "scale", "power") if getattr(s, k) != 1.0)
        lines.append(f'  {{ name = "{s.name}", of = {of}{extra} }},')
    lines += ["]", "vectors = ["]
    for v in c.vectors:
        lines.append(f'  {{ name = "{v.name}", of = "{v.of}"' + (", perp = true" if v.perp else "") + " },")
    lines += ["]", "", "[P]  # rows = vectors, columns = scalars"]
    width = max(len(n) for n in c.vector_names)
    for r, row in zip(c.vector_names, c.P):
        cells = ", ".join(f"{k} = {_fmt(x)}" for k, x in zip(c.scalar_names, row))
        lines.append(f"{r.ljust(width)} = {{ {cells} }}")
    if meta:
        lines += ["", "[meta]"] + [f"{k} = {_toml_value(v)}" for k, v in meta.items()]
    return "\n".join(lines) + "\n"


def controller_to_dict(c: Controller) -> dict:
    """A complete params table for ``c`` (plain Python), as ``controller_from_dict`` reads it."""
    scalars = []
    for s in c.scalars:
        d: dict[str, Any] = {"name": s.name, "of": list(s.of) if len(s.of) > 1 else s.of[0]}
        d.update({k: float(getattr(s, k)) for k in ("gain", "scale", "power") if getattr(s, k) != 1.0})
        scalars.append(d)
    vectors = [{"name": v.name, "of": v.of, **({"perp": True} if v.perp else {})} for v in c.vectors]
    return {
        "gain": float(c.gain),
        "speed_rule": c.speed_rule,
        "max_speed_mps": float(c.max_speed_mps),
        "scalars": scalars,
        "vectors": vectors,
        "P": [list(row) for row in c.P],
    }
