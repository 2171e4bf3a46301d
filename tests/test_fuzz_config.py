"""Bad configuration, fuzzed: every field of Config with a wrong type and, where it has a range,
a value outside it; files that are no configuration at all. Each must be a ConfigError (exit 2)
naming the key as the file spells it."""

from __future__ import annotations

import subprocess
import sys
import types
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import annotated_types as at
import pytest
from pydantic import BaseModel

from efrs_service.cli import main
from efrs_service.config import Config, ConfigError, load_config, parse_config

ROOT = Path(__file__).resolve().parent.parent

# Ranges that live in validators rather than in Field(): the field's key -> values outside them.
VALIDATED = {
    "pipeline.mount.camera_to_imu": [[[1, 0, 0], [0, 1, 0], [0, 0, -1]], [[2, 0, 0], [0, 1, 0], [0, 0, 1]]],
    "pipeline.filter.median_window_indoor": [8],
    "pipeline.filter.median_window_outdoor": [10],
    "source.imu_outputs": [["acceleration"], []],
    "source.imu_reconnect_backoff_s": [[2.0, 1.0], [0.0, 1.0], [1.0, 61.0]],
    "source.camera_reconnect_backoff_s": [[2.0, 1.0], [0.0, 1.0], [1.0, 61.0]],
}
# Combinations a model validator refuses: (data, a fragment the message must hold).
CROSS_FIELD = [
    ({"pipeline": {"filter": {"hmm_blind_reach_m": 2.0, "hmm_full_reach_m": 1.0}}}, "hmm_blind_reach_m"),
    ({"source": {"kind": "live", "imu_stale_after_s": 2.0}}, "imu_stale_after_s"),
    ({"source": {"kind": "live", "imu_rate_hz": 1}}, "imu_stall_timeout_s"),  # 3 periods = 3 s > 1 s
    ({"source": {"kind": "rrf", "path": "a.rrf", "imu": "a.mcap", "assume_level": True}}, "assume_level"),
]
# Fields with no range to leave: any value of the right type is one the service can run with.
UNBOUNDED = {"source.path", "source.camera_id", "source.camera_use_case", "source.camera_exposure",
             "pipeline.classifier.model", "pipeline.classifier.metadata", "service.recordings_dir",
             "service.cors_origins", "source.loop", "pipeline.mount.calibration", "pipeline.unknown.enabled",
             "pipeline.mount.refine.enabled", "pipeline.countdown.enabled", "pipeline.stairs.flight.enabled",
             "source.imu", "source.assume_level", "service.viewable.enabled"}  # fmt: skip


class Leaf(typing.NamedTuple):
    key: str  # as the file spells it: source.imu_port, not pydantic's source.live.imu_port
    annotation: Any
    metadata: list[Any]
    wrap: Any  # value -> the whole config data with it at `key`


def _members(annotation: Any) -> list[Any]:
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return [a for a in typing.get_args(annotation) if a is not type(None)]
    return [annotation]


def _is_model(annotation: Any) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, BaseModel)


def leaves(model: type[BaseModel] = Config, prefix: str = "", wrap: Any = lambda v: v) -> Iterator[Leaf]:
    """Every leaf field of `model`, recursively; each variant of a tagged union with its tag set."""
    for name, field in model.model_fields.items():
        members = _members(field.annotation)
        key = f"{prefix}{name}"
        if field.discriminator is not None:
            for variant in members:
                tag = variant.model_fields[field.discriminator].default
                yield from leaves(variant, f"{key}.", lambda v, w=wrap, n=name, t=tag: w({n: {"kind": t, **v}}))
        elif len(members) == 1 and _is_model(members[0]):
            yield from leaves(members[0], f"{key}.", lambda v, w=wrap, n=name: w({n: v}))
        elif name != "kind":  # the tag itself: covered by test_the_source_kind_is_checked
            yield Leaf(key, field.annotation, list(field.metadata), lambda v, w=wrap, n=name: w({n: v}))


LEAVES = list(leaves())
# Keys the source variants share (timing, loop) appear once per variant: the index tells them apart.
IDS = [f"{leaf.key}[{i}]" for i, leaf in enumerate(LEAVES)]
# Defects found here in code this file's author may not change, reported; strict: a fix shows up.
REPORTED: dict[tuple[str, str], str] = {}  # all fixed


def params(test: str, chosen: list[Leaf]) -> list[Any]:
    return [pytest.param(leaf, id=IDS[LEAVES.index(leaf)],
                         marks=[pytest.mark.xfail(strict=True, raises=TypeError,
                                                  reason=f"{REPORTED[test, leaf.key]} — reported")]
                         if (test, leaf.key) in REPORTED else [])
            for leaf in chosen]  # fmt: skip


def wrong_type(annotation: Any) -> list[Any]:
    """Values no member of `annotation` takes, even by YAML's lax reading (yes/on are booleans)."""
    members = _members(annotation)
    kinds = {typing.get_origin(m) or m for m in members}
    if tuple in kinds:
        return ["one", 3.5, {"a": 1}]
    if kinds & {int, float}:
        return ["fast", [1], {"a": 1}, "1e3x"]
    if Literal in kinds or str in kinds:
        return [[1], {"a": 1}, 12.5, True]  # pydantic never reads a number or a bool as a string
    if bool in kinds:
        return ["maybe", 2, [True]]
    if Path in kinds:
        return [12, [1], {"a": 1}]
    raise AssertionError(f"no wrong-type value known for {annotation}")


def out_of_range(leaf: Leaf) -> list[Any]:
    values: list[Any] = []
    whole = _members(leaf.annotation)[0] is int
    step = 1 if whole else 1e-6
    for constraint in leaf.metadata:
        if isinstance(constraint, at.Gt):
            values += [constraint.gt, constraint.gt - 1]
        elif isinstance(constraint, at.Ge):
            values.append(constraint.ge - step)
        elif isinstance(constraint, at.Lt):
            values.append(constraint.lt)
        elif isinstance(constraint, at.Le):
            values += [constraint.le + step, float("inf")] if not whole else [constraint.le + step, 10**30]
        elif isinstance(constraint, at.MinLen):
            values.append("x" * (constraint.min_length - 1))
    literal = [m for m in _members(leaf.annotation) if typing.get_origin(m) is Literal]
    if literal and not values and len(_members(leaf.annotation)) == 1:
        values.append("no-such-choice")
    if any(not whole and isinstance(c, at.Le) for c in leaf.metadata):
        values.append(float("nan"))
    return values + VALIDATED.get(leaf.key, [])


def assert_config_error(data: dict, key: str) -> str:
    with pytest.raises(ConfigError) as err:
        parse_config(data)
    message = str(err.value)
    assert key in message, f"{data} -> {message!r} does not name {key}"
    assert "Traceback" not in message
    return message


def test_the_walk_reaches_every_field_and_every_range() -> None:
    keys = {leaf.key for leaf in LEAVES}
    # a sample of what is nested deepest, so a walk that stopped early cannot pass
    assert {"pipeline.mount.camera_to_imu", "pipeline.sync.imu_latency_ms", "source.imu_stale_after_s",
            "source.duration_s", "service.cors_origins"} <= keys  # fmt: skip
    unranged = {leaf.key for leaf in LEAVES if not out_of_range(leaf)}
    assert unranged == UNBOUNDED, f"fields with no out-of-range case: {sorted(unranged - UNBOUNDED)}"
    assert set(VALIDATED) <= keys


@pytest.mark.parametrize("leaf", params("wrong_type", LEAVES))
def test_every_field_refuses_a_wrong_type_naming_it(leaf: Leaf) -> None:
    for value in wrong_type(leaf.annotation):
        assert_config_error(leaf.wrap(value), leaf.key)


@pytest.mark.parametrize("leaf", params("out_of_range", [leaf for leaf in LEAVES if out_of_range(leaf)]))
def test_every_range_refuses_a_value_outside_it_naming_the_field(leaf: Leaf) -> None:
    for value in out_of_range(leaf):
        assert_config_error(leaf.wrap(value), leaf.key)


@pytest.mark.parametrize(("data", "fragment"), CROSS_FIELD)
def test_cross_field_rules_name_the_fields(data: dict, fragment: str) -> None:
    section = next(iter(data))
    assert assert_config_error(data, fragment).split(": ", 1)[1].startswith(section)


@pytest.mark.parametrize("kind", [7, "usb", None, ["live"], ""])
def test_the_source_kind_is_checked(kind: Any) -> None:
    message = assert_config_error({"source": {"kind": kind}}, "source.kind")
    assert "simulated" in message and "replay" in message and "live" in message


def test_an_unknown_key_in_a_source_names_it_and_that_source_s_keys() -> None:
    message = assert_config_error({"source": {"kind": "live", "imu_prot": "/dev/ttyUSB0"}}, "source.imu_prot")
    assert "imu_port" in message and "see config.yaml" not in message
    assert ".live." not in message  # pydantic's tag is not a key of the file


def test_a_value_of_a_type_yaml_has_but_json_has_not_is_refused_by_name(tmp_path: Path) -> None:
    path = tmp_path / "dated.yaml"
    path.write_text("service:\n  api_token: 2024-01-01\n")  # a YAML date, not a string
    with pytest.raises(ConfigError, match=r"service\.api_token"):
        load_config(path)


def test_yaml_booleans_are_not_numbers(tmp_path: Path) -> None:
    # YAML 1.1: `on` is True, which lax validation took as exposure 1 us or window 1.0 m
    path = tmp_path / "on.yaml"
    path.write_text("pipeline:\n  geometry:\n    window_m: on\n")
    with pytest.raises(ConfigError, match=r"pipeline\.geometry\.window_m"):
        load_config(path)
    path.write_text("service:\n  port: '8000'\n")
    with pytest.raises(ConfigError, match=r"service\.port"):
        load_config(path)


def test_a_huge_bad_value_is_shown_cut_short() -> None:
    message = assert_config_error({"service": {"host": ["x" * 1_000_000]}}, "service.host")
    assert len(message) < 500


@pytest.mark.parametrize(("text", "fragment"), [
    ("pipeline: [unclosed\n", "not valid YAML"),
    ("\tpipeline:\n\t\tx: 1\n", "not valid YAML"),
    ("- 1\n- 2\n", "top level must be a mapping"),
    ("just a string\n", "top level must be a mapping"),
    ("42\n", "top level must be a mapping"),
    ("!!python/object:os.system {}\n", "not valid YAML"),
    ("a: " + "[" * 20_000 + "]" * 20_000 + "\n", "nested too deeply"),
    ("x: &x [*x]\n", "nesting"),  # a YAML alias loop
    ("\n".join([f"k{i}: &k{i} [{', '.join([f'*k{i - 1}'] * 10)}]" if i else "k0: &k0 [1, 1, 1, 1, 1, 1, 1, 1]"
                for i in range(9)]) + "\npipeline: {mount: {camera_to_imu: *k8}}\n", "values"),  # an alias bomb
], ids=["unclosed", "tabs", "list", "string", "number", "python-tag", "deep", "alias-loop", "alias-bomb"])  # fmt: skip
def test_files_that_are_not_a_configuration(tmp_path: Path, text: str, fragment: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=fragment) as err:
        load_config(path)
    assert str(path) in str(err.value)


def test_a_binary_file_a_directory_and_a_missing_file(tmp_path: Path) -> None:
    binary = tmp_path / "config.yaml"
    binary.write_bytes(b"\xff\xfe\x00pipeline")
    with pytest.raises(ConfigError, match="UTF-8"):
        load_config(binary)
    with pytest.raises(ConfigError, match="cannot read configuration"):
        load_config(tmp_path)
    with pytest.raises(ConfigError, match="cannot read configuration"):
        load_config(tmp_path / "missing.yaml")


def test_an_empty_file_is_all_defaults(tmp_path: Path) -> None:
    for text in ("", "\n\n# only a comment\n", "---\n"):
        path = tmp_path / "empty.yaml"
        path.write_text(text)
        assert load_config(path) == Config()


def test_the_shipped_config_still_loads_strictly() -> None:
    assert load_config(ROOT / "config.yaml").source.kind == "replay"


@pytest.mark.parametrize(("text", "key"), [
    ("source:\n  kind: live\n  imu_rate_hz: many\n", "source.imu_rate_hz"),
    ("pipeline:\n  sync:\n    imu_max_age_ms: 5000\n", "pipeline.sync.imu_max_age_ms"),
    ("service:\n  ws_ping_s: often\n", "service.ws_ping_s"),
    ("- not\n- a mapping\n", "top level must be a mapping"),
], ids=["wrong-type", "out-of-range", "not-a-number", "not-a-mapping"])  # fmt: skip
def test_the_cli_exits_2_naming_the_key(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str,
                                        key: str) -> None:  # fmt: skip
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    assert main(["--config", str(path), "demo"]) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err


@pytest.mark.timeout(120)
@pytest.mark.parametrize("bad", ["field", "directory"])
def test_the_real_command_exits_2_without_a_traceback(tmp_path: Path, bad: str) -> None:
    path = tmp_path / "bad.yaml"
    if bad == "field":
        path.write_text("source:\n  kind: simulated\n  duration_s: -1\n")
    else:
        path.mkdir()
    result = subprocess.run([sys.executable, "-m", "efrs_service", "--config", str(path), "demo"],
                            capture_output=True, text=True, timeout=60, cwd=tmp_path)  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    assert ("source.duration_s" if bad == "field" else "Is a directory") in result.stderr, result.stderr


@pytest.mark.parametrize("exposure", [0, -5])
def test_a_non_positive_exposure_time_is_a_config_error(exposure: int) -> None:
    assert_config_error({"source": {"kind": "live", "camera_exposure": exposure}}, "source.camera_exposure")
