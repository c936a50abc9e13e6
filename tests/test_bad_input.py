"""Property-based bad input: malformed, truncated and mistyped YAML, model and target files.

Every case ends with one clear line and exit code 2 (or a typed `RodservoError` for library
callers), never a traceback, and never connects to a robot.
"""
import io
import json
import threading
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rodservo.cli import main
from rodservo.config import Config, ConfigError, config_from_mapping, describe
from rodservo.controller.features import PCAFeatures
from rodservo.errors import InputError, RodservoError
from rodservo.models import load_feature_map, save_feature_map
from rodservo.session import load_target_file

KEYS = [k for k, tp, _, _ in describe(Config) if tp not in ("mapping", "list of mappings") and "[]" not in k]
JUNK = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                 st.text(max_size=12), st.lists(st.floats(allow_nan=True), max_size=8),
                 st.dictionaries(st.text(max_size=5), st.integers(), max_size=3))


def _cli(argv):
    err, out = io.StringIO(), io.StringIO()
    with redirect_stderr(err), redirect_stdout(out):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse
            code = exc.code
    return code, err.getvalue()


def _assert_one_clear_line(code, err):
    assert code == 2, err
    assert "Traceback" not in err
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("rodservo: "), err


def _nest(dotted, value):
    d = {}
    node = d
    parts = dotted.split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value
    return d


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(key=st.sampled_from(KEYS), value=JUNK)
def test_mistyped_values_are_refused_or_accepted_cleanly(key, value):
    data = _nest(key, value)
    try:
        cfg = config_from_mapping(data, "fuzz.yaml")
    except ConfigError as exc:
        msg = str(exc)
        assert msg.startswith("fuzz.yaml: ") and "\n" not in msg
        return
    assert isinstance(cfg, Config)  # a value of the right type and range is fine


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                   HealthCheck.function_scoped_fixture])
@given(cut=st.integers(0, 4000), noise=st.binary(max_size=40))
def test_truncated_or_corrupted_yaml_files_give_exit_2_and_one_line(tmp_path_factory, cut, noise):
    text = Path(__file__).resolve().parents[1].joinpath("config", "dual_ur5.yaml").read_text()
    path = tmp_path_factory.mktemp("y") / "c.yaml"
    path.write_bytes(text[:cut].encode() + noise)
    try:
        from rodservo.config import load_config

        load_config(path)
        return  # still a valid config: nothing to refuse
    except RodservoError:
        pass
    threads = threading.active_count()
    code, err = _cli(["config", "--config", str(path)])
    _assert_one_clear_line(code, err)
    assert threading.active_count() == threads  # nothing was started


@settings(max_examples=100, deadline=None)
@given(blob=st.binary(max_size=300))
def test_random_bytes_are_not_a_model(tmp_path_factory, blob):
    p = tmp_path_factory.mktemp("m") / "model.pt"
    p.write_bytes(blob)
    with pytest.raises(InputError) as exc:
        load_feature_map(p)
    assert "\n" not in str(exc.value)


@pytest.fixture(scope="module")
def good_model(tmp_path_factory):
    rng = np.random.default_rng(0)
    fm = PCAFeatures.fit(rng.normal(size=(40, 50, 2)), 4, meta={"image_size": [640, 480]})
    p = tmp_path_factory.mktemp("good") / "pca.pt"
    save_feature_map(fm, p)
    return p


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frac=st.floats(0.0, 0.99))
def test_truncated_models_are_refused(good_model, tmp_path_factory, frac):
    data = good_model.read_bytes()
    p = tmp_path_factory.mktemp("t") / "cut.pt"
    p.write_bytes(data[: int(len(data) * frac)])
    with pytest.raises(InputError):
        load_feature_map(p)


@settings(max_examples=150, deadline=None)
@given(payload=st.recursive(JUNK,
                            lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=4), c, max_size=3),
                            max_leaves=20))
def test_bad_target_files_are_refused(tmp_path_factory, payload):
    p = tmp_path_factory.mktemp("tg") / "target.json"
    p.write_text(json.dumps(payload, allow_nan=True))
    with pytest.raises(InputError) as exc:
        load_target_file(str(p), 50)
    assert "\n" not in str(exc.value)


def test_bad_target_through_the_cli_never_connects_the_robots(tmp_path):
    p = tmp_path / "target.json"
    p.write_text(json.dumps({"centerline": [[1, 2]] * 49}))
    threads = threading.active_count()
    code, err = _cli(["run", "--driver", "fake", "--no-status", "--log-dir", str(tmp_path / "runs"),
                      "--set", "target.mode=file", "--set", f"target.file={p}"])
    _assert_one_clear_line(code, err)
    assert "(49, 2)" in err
    assert threading.active_count() == threads  # no fake controller thread was started


@pytest.mark.parametrize("n,size,match", [(40, [640, 480], "made for N = 40"),
                                           (50, [320, 240], "made for 320x240 images")])
def test_model_that_does_not_fit_the_config_is_refused(tmp_path, n, size, match):
    fm = PCAFeatures.fit(np.random.default_rng(0).normal(size=(30, n, 2)), 4, meta={"image_size": size})
    save_feature_map(fm, tmp_path / "m.pt")
    code, err = _cli(["run", "--driver", "sim", "--no-status", "--log-dir", str(tmp_path),
                      "--set", f"features.model={tmp_path / 'm.pt'}", "--set", "features.p=4"])
    _assert_one_clear_line(code, err)
    assert match in err


@pytest.mark.parametrize("argv", [["bench", "control", "--estimators", "r1,newton"],
                                  ["bench", "control", "--estimators", " , "]])
def test_bench_control_refuses_unknown_estimators_before_running(argv):
    code, err = _cli(argv)
    _assert_one_clear_line(code, err)
    assert "--estimators" in err and "r1, sr1, dfp, bfgs" in err


# ---------------------------------------------------------------------------- command-line overrides
_PATH_PART = st.one_of(st.sampled_from(["loop", "robot", "arms", "arms[0]", "arms[1]", "arms[9]", "host", "rate_hz",
                                        "ur5", "caps", "[0]", "", "x[", "0", "a-b", "saturation[2]"]),
                       st.text(max_size=6))
_YAML_VALUE = st.one_of(st.sampled_from(["1", "1e300", "1.0e+300", "-1", "nan", ".inf", "null", "[1, 2]", "{a: 1}",
                                         "&a [*a]", "'x'", "[", "9" * 400, "0.0.0.0", "::", "a:b"]),
                        st.text(max_size=10))


@settings(max_examples=300, deadline=None)
@given(parts=st.lists(_PATH_PART, min_size=1, max_size=4), value=_YAML_VALUE)
def test_any_set_override_is_refused_or_accepted_cleanly(parts, value):
    import argparse

    from rodservo.commands.common import load_with_overrides

    args = argparse.Namespace(config=None, driver=None, camera=None, arm_host=[],
                              overrides=[".".join(parts) + "=" + value])
    try:
        cfg = load_with_overrides(args, resolve_hosts=False)
    except ConfigError as exc:
        assert "\n" not in str(exc) and len(str(exc)) < 600
        return
    assert isinstance(cfg, Config)


@settings(max_examples=300, deadline=None)
@given(host=st.one_of(st.text(max_size=30), st.from_regex(r"[a-z0-9.:\[\]/ %-]{0,30}", fullmatch=True)))
def test_any_arm_host_is_refused_or_accepted_cleanly(host):
    import argparse

    from rodservo.commands.common import load_with_overrides

    args = argparse.Namespace(config=None, driver="sim", camera=None, arm_host=[f"left={host}"], overrides=[])
    try:
        cfg = load_with_overrides(args)  # sim: spelling only, never a lookup
    except ConfigError as exc:
        assert "\n" not in str(exc) and "arm 'left'" in str(exc) or "--arm-host" in str(exc)
        return
    assert cfg.robot.arms[0].host == host
