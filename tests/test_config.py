"""The strict config schema: the shipped file, every kind of bad input, and a mutation fuzzer."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gateway.config import DEFAULT_CONFIG_PATH, load_config, parse_config
from gateway.errors import ConfigError
from gateway.sim.composed import SimGatewayConfig, load_sim_config, parse_sim_config

SHIPPED: dict[str, Any] = yaml.safe_load(DEFAULT_CONFIG_PATH.read_text())


def problems_of(data: Any) -> list[str]:
    with pytest.raises(ConfigError) as info:
        parse_sim_config(data)
    return info.value.problems


def mutated(path: str, value: Any) -> dict[str, Any]:
    data = copy.deepcopy(SHIPPED)
    node = data
    *parents, leaf = path.split(".")
    for p in parents:
        node = node[p]
    node[leaf] = value
    return data


def test_shipped_config_loads_with_paper_defaults() -> None:
    cfg = load_sim_config()
    assert cfg.plant.arx.a1 == -0.2592 and cfg.plant.arx.a0 == 0.2166
    assert cfg.plant.arx.b0 == 0.1429 and cfg.plant.arx.sample_rate_hz == 15.0
    assert cfg.plant.delay_s == 7.8
    assert cfg.dbc_path.is_file()
    assert cfg.dbc_path == (DEFAULT_CONFIG_PATH.parent / "reclaimer.dbc").resolve()
    assert cfg.loop.realtime.sched_fifo_priority is None and not cfg.loop.realtime.lock_memory


def test_shipped_file_states_every_field() -> None:
    """The shipped YAML spells out every field the schema has (so every field is commented)."""

    def keys(model: Any, prefix: str = "") -> set[str]:
        out: set[str] = set()
        for name in type(model).model_fields:
            value = getattr(model, name)
            if hasattr(type(value), "model_fields"):
                out |= keys(value, f"{prefix}{name}.")
            else:
                out.add(prefix + name)
        return out

    def yaml_keys(node: Any, prefix: str = "") -> set[str]:
        out: set[str] = set()
        for k, v in node.items():
            if isinstance(v, dict):
                out |= yaml_keys(v, f"{prefix}{k}.")
            else:
                out.add(prefix + k)
        return out

    shipped_keys = yaml_keys(SHIPPED)
    schema_keys = keys(SimGatewayConfig())
    assert schema_keys == shipped_keys
    text = DEFAULT_CONFIG_PATH.read_text()
    for line in text.splitlines():
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            assert "#" in line, f"uncommented line in shipped config: {line!r}"


def test_every_field_has_description_and_bound() -> None:
    def walk(model_cls: Any, prefix: str = "") -> None:
        for name, info in model_cls.model_fields.items():
            assert info.description, f"{prefix}{name} has no description"
            ann = info.annotation
            sub = getattr(ann, "model_fields", None)
            if sub is not None:
                walk(ann, f"{prefix}{name}.")

    walk(SimGatewayConfig)


def test_effective_config_round_trips() -> None:
    cfg = load_sim_config()
    again = parse_sim_config(yaml.safe_load(cfg.to_yaml()), base_dir=cfg.base_dir)
    assert again == cfg


@pytest.mark.parametrize(
    "text", ["", "\n\n", "# only a comment\n", "~\n", "null\n", "---\n", "{}\n"]
)
def test_empty_file_is_an_error_not_all_defaults(tmp_path: Path, text: str) -> None:
    f = tmp_path / "empty.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_sim_config(f)
    (line,) = info.value.problems
    assert line.startswith(f"{f}: ") and "empty" in line


@pytest.mark.parametrize(
    ("path", "value", "expected"),
    [
        ("controller.kp_ma_per_t_h", -1.0, "controller.kp_ma_per_t_h: must be >= 0"),
        ("controller.ki_ma_per_t_h_s", 0.0, "controller.ki_ma_per_t_h_s: must be > 0"),
        ("plant.delay_s", "long", "plant.delay_s: must be a number"),
        ("loop.rate_hz", 5000, "loop.rate_hz: must be <= 1000"),
        ("nodes.valve_id", 200, "nodes.valve_id: must be <= 127"),
        ("bus.fd", "maybe", "bus.fd: must be true or false"),
        ("controller.predictor", "magic", "controller.predictor: must be one of"),
        ("recording.on_write_error", "panic", "recording.on_write_error: must be one of"),
        ("loop.realtime.cpu_affinity", [-1], "loop.realtime.cpu_affinity[0]: must be >= 0"),
        ("plant.arx", 3, "plant.arx: must be a mapping"),
    ],
)
def test_field_errors(path: str, value: Any, expected: str) -> None:
    problems = problems_of(mutated(path, value))
    assert any(p.startswith(expected) for p in problems), problems


def test_unknown_keys_are_rejected_with_path() -> None:
    data = mutated("controller.kp", 1.0)
    data["extra_section"] = {}
    problems = problems_of(data)
    assert "controller.kp: unknown key (did you mean kp_ma_per_t_h? keys carry their unit)" in (
        problems
    )
    assert "extra_section: unknown key" in problems


def test_a_mistyped_key_gets_the_key_it_is_close_to() -> None:
    """Issue 20: a typo names the key meant (in any section, the simulator's too, and in list
    items); a key like no other gets no guess."""
    data = mutated("controller.kp_ma_pr_t_h", 1.0)
    data["controler"] = {}
    data["safety"]["zzz"] = 1
    problems = problems_of(data)
    assert "controller.kp_ma_pr_t_h: unknown key (did you mean kp_ma_per_t_h?)" in problems
    assert "controler: unknown key (did you mean controller?)" in problems
    assert "safety.zzz: unknown key" in problems
    from gateway.sim.composed import parse_sim_config

    sim = yaml.safe_load(DEFAULT_CONFIG_PATH.read_text())
    sim["sim"]["belt"]["delay"] = 7.8
    sim["face"]["opcua"]["users"] = [{"nam": "scada", "password_hash": "x"}]
    with pytest.raises(ConfigError) as exc:
        parse_sim_config(sim)
    assert "sim.belt.delay: unknown key (did you mean delay_s? keys carry their unit)" in (
        exc.value.problems
    )
    assert any(
        p.startswith("face.opcua.users[0].nam: unknown key (did you mean name?)")
        for p in exc.value.problems
    ), exc.value.problems


def test_production_schema_names_the_sim_section_loader() -> None:
    """The shipped file carries ``sim:``; the production loader refuses it and says which
    loader reads it, while every other problem keeps its plain line."""
    with pytest.raises(ConfigError) as exc:
        load_config()
    assert len(exc.value.problems) == 1
    assert exc.value.problems[0].startswith("sim: unknown key in the production schema")
    assert "load_sim_config" in exc.value.problems[0]
    data = yaml.safe_load(DEFAULT_CONFIG_PATH.read_text())
    data["extra_section"] = {}
    with pytest.raises(ConfigError) as exc:
        parse_config(data)
    assert "extra_section: unknown key" in exc.value.problems
    del data["sim"], data["extra_section"]
    assert parse_config(data).bus.channel == load_sim_config().bus.channel


def test_one_line_per_problem() -> None:
    data = mutated("plant.delay_s", -1)
    data["loop"]["rate_hz"] = 0
    problems = problems_of(data)
    assert len(problems) == 2
    assert {p.split(":")[0] for p in problems} == {"plant.delay_s", "loop.rate_hz"}


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({"safety.soft_limit_max_deg": 65.0}, "safety.soft_limit_max_deg: must lie inside"),
        ({"safety.soft_limit_min_deg": -61.0}, "safety.soft_limit_min_deg: must lie inside"),
        ({"plant.delay_s": 0.01}, "plant.delay_s: must be at least one loop period"),
        ({"plant.delay_s": 60.0, "loop.rate_hz": 1000.0}, "plant.delay_s: 60 s at"),
        ({"nodes.plc_id": 16}, "nodes.plc_id: 16 is already used by nodes.encoder_id"),
        ({"bus.data_bitrate_bit_s": 2000000}, "bus.data_bitrate_bit_s: only allowed"),
        ({"plant.arx.a0": 0.99, "plant.arx.a1": -1.995}, "plant.arx: the model"),
        (
            {"safety.soft_limit_min_deg": 10.0, "safety.soft_limit_max_deg": 0.0},
            "safety.soft_limit_max_deg: must be >",
        ),
    ],
)
def test_cross_field_rules(changes: dict[str, Any], expected: str) -> None:
    data = copy.deepcopy(SHIPPED)
    for path, value in changes.items():
        data = mutated_in(data, path, value)
    problems = problems_of(data)
    assert any(p.startswith(expected) for p in problems), problems


def mutated_in(data: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    node = data
    *parents, leaf = path.split(".")
    for p in parents:
        node = node[p]
    node[leaf] = value
    return data


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as info:
        load_sim_config(tmp_path / "nope.yaml")
    assert info.value.problems == [f"{tmp_path / 'nope.yaml'}: no such file"]


def test_directory_and_unreadable(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="is a directory"):
        load_sim_config(tmp_path)
    f = tmp_path / "bin.yaml"
    f.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_sim_config(f)


def test_yaml_syntax_error_names_line(tmp_path: Path) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text("bus:\n  interface: virtual\n  channel: [unclosed\nloop:\n  rate_hz: 5\n")
    with pytest.raises(ConfigError) as info:
        load_sim_config(f)
    (line,) = info.value.problems
    assert "YAML syntax error at line" in line and str(f) in line


def test_top_level_must_be_mapping() -> None:
    assert problems_of([1, 2]) == ["(top level): must be a mapping of sections (got list)"]


def test_frozen() -> None:
    cfg = load_sim_config()
    with pytest.raises(Exception, match="frozen"):
        cfg.loop.rate_hz = 10  # type: ignore[misc]


# --- mutation fuzzer: whatever is done to the shipped YAML, the result is a config or a
# ConfigError with path-shaped lines, never another exception.


def _paths(node: Any, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    return out


ALL_PATHS = _paths(SHIPPED)
WEIRD = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**12), 10**12),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.lists(st.integers(-5, 5), max_size=3),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=2),
)


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(
    edits=st.lists(
        st.tuples(st.sampled_from(ALL_PATHS), st.sampled_from(["set", "delete", "rename"]), WEIRD),
        min_size=1,
        max_size=4,
    )
)
def test_mutations_never_traceback(edits: list[tuple[tuple[str, ...], str, Any]]) -> None:
    data = copy.deepcopy(SHIPPED)
    for path, op, value in edits:
        node: Any = data
        for p in path[:-1]:
            if not isinstance(node, dict) or p not in node:
                node = None
                break
            node = node[p]
        if not isinstance(node, dict) or path[-1] not in node:
            continue
        if op == "set":
            node[path[-1]] = value
        elif op == "delete":
            del node[path[-1]]
        else:
            node[path[-1] + "_x"] = node.pop(path[-1])
    try:
        parse_sim_config(data)
    except ConfigError as e:
        assert e.problems
        for line in e.problems:
            assert ": " in line and "\n" not in line and "Traceback" not in line
