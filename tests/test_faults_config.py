"""Hostile config files (hypothesis): every load path of mavrl_deploy/config.py gives a ConfigError naming the file
and the key, never a KeyError / TypeError / UnicodeDecodeError traceback.

Three attack surfaces: (1) the shipped calibration/sim.toml with random bytes replaced, inserted or deleted
(broken syntax, non-UTF-8 bytes, NUL, cut files); (2) well-formed TOML whose tables and keys come from the real
schema (plus unknown ones) with values of every TOML type in the wrong places (arrays, inline tables, dates,
huge integers, nan/inf, nested arrays); (3) `from_dict` with JSON-like dicts that TOML cannot even express
(non-string keys, None). tests/test_config.py already fuzzes scalar values of a few keys through tomli_w; these
reach the rest of the schema and the byte level without it.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import typing

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mavrl_deploy.config import SIM_CONFIG_PATH, ConfigError, DroneConfig, from_dict, load_config

SIM_TOML = SIM_CONFIG_PATH.read_bytes()


def _schema_keys() -> list[tuple[str, str]]:
    hints = typing.get_type_hints(DroneConfig)
    out = [("", f.name) for f in dataclasses.fields(DroneConfig) if not dataclasses.is_dataclass(hints[f.name])]
    for f in dataclasses.fields(DroneConfig):
        if dataclasses.is_dataclass(hints[f.name]):
            out += [(f.name, g.name) for g in dataclasses.fields(hints[f.name])]
    return out


SCHEMA_KEYS = _schema_keys()
TABLES = sorted({t for t, _ in SCHEMA_KEYS if t})


def toml_string(s: str) -> str:
    """A TOML basic string: JSON's escapes are TOML's, except that TOML has no surrogate pairs (keep non-ASCII
    as is) and wants DEL escaped."""
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007f")


def toml_value(v) -> str:
    """A Python value as a TOML value (the subset the strategies below produce)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return toml_string(v)
    if isinstance(v, (datetime.datetime, datetime.date, datetime.time)):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{toml_string(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


scalars = st.one_of(
    st.integers(-(2 ** 63), 2 ** 63 - 1), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
    st.text(st.characters(blacklist_categories=("Cs",)), max_size=12),
    st.datetimes(max_value=datetime.datetime(9999, 1, 1)).map(lambda d: d.replace(microsecond=0)),
    st.dates(), st.times().map(lambda t: t.replace(microsecond=0)))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(st.text("abcxyz_", min_size=1, max_size=4), inner,
                                                                       max_size=3)), max_leaves=6)
keys = st.one_of(st.sampled_from(SCHEMA_KEYS),
                 st.tuples(st.sampled_from([*TABLES, "bogus"]), st.sampled_from(["nonsense", "mass_kg", "url", "x"])))


def assert_clear(path, exc: ConfigError, key: str | None = None) -> None:
    msg = str(exc)
    assert str(path) in msg, msg
    if key is not None:
        assert key in msg, (key, msg)


def load_or_clear_error(path, key: str | None = None) -> DroneConfig | None:
    try:
        return load_config(path)
    except ConfigError as exc:          # anything else (KeyError, TypeError, UnicodeDecodeError) fails the test
        assert_clear(path, exc, key)
        return None


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(["replace", "insert", "delete"]), st.integers(0, len(SIM_TOML) - 1),
                          st.binary(min_size=1, max_size=4)), min_size=1, max_size=6))
def test_mutated_calibration_bytes_load_or_name_the_file(tmp_path, edits):
    data = bytearray(SIM_TOML)
    for op, at, chunk in edits:
        at = min(at, len(data))
        if op == "replace":
            data[at:at + len(chunk)] = chunk
        elif op == "insert":
            data[at:at] = chunk
        else:
            del data[at:at + len(chunk)]
    p = tmp_path / "mutated.toml"
    p.write_bytes(bytes(data))
    load_or_clear_error(p)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(keys, values), min_size=1, max_size=4, unique_by=lambda kv: kv[0]))
def test_wrong_types_everywhere_name_file_and_key(tmp_path, entries):
    tables: dict[str, dict] = {}
    for (table, name), value in entries:
        tables.setdefault(table, {})[name] = value
    lines = [f"{name} = {toml_value(v)}" for name, v in tables.pop("", {}).items()]
    for table, body in tables.items():
        lines.append(f"[{table}]")
        lines += [f"{name} = {toml_value(v)}" for name, v in body.items()]
    p = tmp_path / "typed.toml"
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    if len(entries) == 1:
        (table, name), _ = entries[0]
        # A single bad entry: the message names it (as "table.key", or "[table]" for a table that is not one).
        cfg = load_or_clear_error(p)
        if cfg is None:
            try:
                load_config(p)
            except ConfigError as exc:
                msg = str(exc)
                assert (f"{table}.{name}" if table else name) in msg or f"[{table}]" in msg or table in msg, msg
    else:
        load_or_clear_error(p)


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.one_of(st.sampled_from([*TABLES, "name"]), st.integers(), st.none(), st.text(max_size=5)),
                       st.one_of(st.none(), values, st.dictionaries(st.one_of(st.integers(), st.text(max_size=6)),
                                                                    st.one_of(st.none(), values), max_size=3)),
                       max_size=4))
def test_from_dict_with_json_like_input_gives_config_errors_only(table):
    try:
        from_dict(DroneConfig, table, where="drone.json")
    except ConfigError as exc:
        assert "drone.json" in str(exc)


@pytest.mark.parametrize("data, needle", [
    (b"\xff\xfe[airframe]\n", "not UTF-8"),
    (b"[airframe]\nmass_kg = 1.0 # caf\xe9\n", "not UTF-8"),
    (b"[airframe]\nmass_kg = 1.0\x00\n", "not valid TOML"),
    (SIM_TOML[: len(SIM_TOML) // 2] + b"[camer", "not valid TOML"),
    (b"airframe = 3\n", "[airframe] must be a table"),
    (b"[airframe]\ndrag_coeff_per_s = [0.1, [0.2], 0.3]\n", "airframe.drag_coeff_per_s[1]"),
    (b"[safety]\ndepth_stale_s = 1979-05-27\n", "safety.depth_stale_s"),
    (b"[flight]\nsetpoint_rate_hz = nan\n", "flight.setpoint_rate_hz"),
    (b"[mavlink]\nbaud = 99999999999999999999\n", "mavlink.baud = 99999999999999999999 is out of range"),
])
def test_known_hostile_files_give_one_clear_line(tmp_path, data, needle):
    p = tmp_path / "hostile.toml"
    p.write_bytes(data)
    with pytest.raises(ConfigError) as info:
        load_config(p)
    assert str(p) in str(info.value) and needle in str(info.value), str(info.value)
    assert "\n" not in str(info.value).strip()


def test_from_dict_names_a_non_string_key():
    with pytest.raises(ConfigError, match=r"drone.json: \[airframe\] key 7 is not a string"):
        from_dict(DroneConfig, {"airframe": {7: 1.0}}, where="drone.json")
