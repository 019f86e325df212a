"""Parameter files are checked before anything starts: one line naming file, node and key."""
import re
import subprocess
import sys
from pathlib import Path

import pytest

from glyco_guard.config import (BASE_CONFIG, CONFIG_DIR, NODE_NAMES, ConfigFileError, load_config,
                                node_key_matches, scenario_file)
from glyco_guard.config_validation import validate
from ros_fixtures import REPO


def write(tmp_path: Path, text: str, name: str = "x.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def check(tmp_path, text, message):
    """The file on top of the base config fails with exactly `<file>: message`."""
    path = write(tmp_path, text)
    with pytest.raises(ConfigFileError) as err:
        validate([BASE_CONFIG, path])
    assert str(err.value) == f"{path}: {message}"


# not a graph's parameter file: each is checked by its own loader and tests (plant_gateway.tag_map,
# glyco_guard.plant_server.dcs_config)
OWN_FORMAT = ("opcua_tag_map.yaml", "plant_server.yaml")


@pytest.mark.parametrize("name", sorted(p.name for p in CONFIG_DIR.glob("*.yaml") if p.name not in OWN_FORMAT))
def test_every_shipped_config_validates(name):
    chain = [BASE_CONFIG] if name == BASE_CONFIG.name else [BASE_CONFIG, CONFIG_DIR / name]
    if name in ("intro.yaml", "theta_sweep.yaml"):   # loaded on top of a case-study scenario
        chain = [BASE_CONFIG, scenario_file("paper"), CONFIG_DIR / name]
    validate(chain)
    validate(chain + [REPO / "test" / "helpers" / "repeatable.yaml"])


def test_unknown_key_with_suggestion(tmp_path):
    check(tmp_path, "safety_filter:\n  ros__parameters:\n    horizn: 5\n",
          "safety_filter: unknown parameter 'horizn' (did you mean 'horizon'?)")


def test_unknown_nested_key(tmp_path):
    check(tmp_path, "perfusion_sim:\n  ros__parameters:\n    reactor:\n      medium:\n        Gln2: 1.0\n",
          "perfusion_sim: unknown parameter 'reactor.medium.Gln2' (did you mean 'reactor.medium.Gln'?)")
    check(tmp_path, "margin_adaptor:\n  ros__parameters:\n    fdsa:\n      n_evals: 4\n",
          "margin_adaptor: unknown parameter 'fdsa.n_evals' (did you mean 'fdsa.n_eval'?)")
    check(tmp_path, "audit_recorder:\n  ros__parameters:\n    zzz: 1\n",
          "audit_recorder: unknown parameter 'zzz'")
    check(tmp_path, "/**:\n  ros__parameters:\n    sed: 3\n",
          "/**: unknown parameter 'sed' (did you mean 'seed'?)")


def test_node_only_parameters_are_known_and_checked(tmp_path):
    ok = write(tmp_path, "safety_filter:\n  ros__parameters:\n    stale_timeout_s: 2.0\n    mode: realtime\n"
                         "perfusion_sim:\n  ros__parameters:\n    step_timeout_s: 3.0\n"
                         "    missed_step_policy: safe\n"
                         "audit_recorder:\n  ros__parameters:\n    output_dir: /tmp/b\n    coalesce_s: 0.0\n",
               "ok.yaml")
    validate([BASE_CONFIG, ok])
    check(tmp_path, "perfusion_sim:\n  ros__parameters:\n    missed_step_policy: skip\n",
          "perfusion_sim: missed_step_policy: must be one of ['plan', 'hold', 'safe'], got 'skip'")
    check(tmp_path, "perfusion_sim:\n  ros__parameters:\n    step_timeout_s: 1.5\n",
          "safety_filter: stale_timeout_s (2.0) must be below perfusion_sim: step_timeout_s (1.5), so "
          "the filter's certified fallback reaches the plant before the plant's own deadline")
    check(tmp_path, "audit_recorder:\n  ros__parameters:\n    coalesce_s: 0.5\n",
          "audit_recorder: coalesce_s: must be in [0.0, 0.1], got 0.5")
    check(tmp_path, "safety_filter:\n  ros__parameters:\n    stale_timeout_s: 0.0\n",
          "safety_filter: stale_timeout_s: must be in [0.001, 3600.0], got 0.0")


def test_wrong_types(tmp_path):
    check(tmp_path, "safety_filter:\n  ros__parameters:\n    deadline_ms: 50\n",
          "safety_filter: deadline_ms: must be a float (ROS 2 does not convert an integer: write 50.0), "
          "got 50")
    check(tmp_path, "safety_filter:\n  ros__parameters:\n    horizon: 3.0\n",
          "safety_filter: horizon: must be an integer, got 3.0")
    check(tmp_path, "perfusion_sim:\n  ros__parameters:\n    uncertainty:\n      measured_rate_includes_noise: 1\n",
          "perfusion_sim: uncertainty.measured_rate_includes_noise: must be true or false, got 1")
    check(tmp_path, "perfusion_sim:\n  ros__parameters:\n    reactor: 3.0\n",
          "perfusion_sim: reactor: must be a mapping of flow, glucose_high, glucose_low, guard_eps, "
          "medium, volume, xv, got 3.0")
    check(tmp_path, "audit_recorder:\n  ros__parameters:\n    topics: measurement\n",
          "audit_recorder: topics: must be a list of strings, got 'measurement'")


def test_out_of_range_from_the_cores_validators(tmp_path):
    check(tmp_path, "safety_filter:\n  ros__parameters:\n    horizon: -3\n",
          "safety_filter: horizon: must be finite and in [1, 500], got -3")
    check(tmp_path, "perfusion_sim:\n  ros__parameters:\n    reactor:\n      volume: -1.0\n",
          "perfusion_sim: reactor.volume: must be > 0 and finite, got -1.0")
    check(tmp_path, "margin_adaptor:\n  ros__parameters:\n    monitor:\n      rho_monitor: 1.5\n",
          "margin_adaptor: monitor.rho_monitor: must be < 1, got 1.5")
    check(tmp_path, "controller:\n  ros__parameters:\n    exploration: 0.995\n",
          "controller: exploration: must be in [0.0, 0.99], got 0.995")
    check(tmp_path, "safety_filter:\n  ros__parameters:\n    theta_min: 0.3\n",
          "safety_filter: theta_min: 0.3 exceeds theta_max 0.2")


def test_a_mismatch_monitor_needs_a_filter_that_estimates_the_mismatch(tmp_path):
    check(tmp_path, "margin_adaptor:\n  ros__parameters:\n    monitor:\n      signal: mismatch\n",
          "margin_adaptor: monitor.signal: 'mismatch' watches the filter's mismatch estimate, but "
          "safety_filter: disturbance_estimate is 'none' (use one_step)")
    check(tmp_path, "margin_adaptor:\n  ros__parameters:\n    monitor:\n      signal: residual\n",
          "margin_adaptor: monitor.signal: must be one of ['cost', 'mismatch'], got 'residual'")
    validate([BASE_CONFIG, write(tmp_path, "safety_filter:\n  ros__parameters:\n    disturbance_estimate: "
                                           "one_step\nmargin_adaptor:\n  ros__parameters:\n    monitor:\n"
                                           "      signal: mismatch\n", "ok.yaml")])


def test_constraint_blocks(tmp_path):
    ok = write(tmp_path, "safety_filter:\n  ros__parameters:\n    constraints: [q_hi]\n"
                         "    q_hi:\n      signal: p_g0\n      sense: lower\n      bound: 30.0\n", "ok.yaml")
    validate([BASE_CONFIG, ok])
    check(tmp_path, "safety_filter:\n  ros__parameters:\n    q_glc_max:\n      bund: 1.0\n",
          "safety_filter: unknown parameter 'q_glc_max.bund' (did you mean 'q_glc_max.bound'?)")
    check(tmp_path, "safety_filter:\n  ros__parameters:\n    q_glc_max:\n      sense: above\n",
          "safety_filter: q_glc_max.sense: must be one of ['upper', 'lower'], got 'above'")


def test_scenario_block(tmp_path):
    check(tmp_path, "scenario:\n  ros__parameters:\n    sampels: 10\n",
          "scenario: unknown parameter 'sampels' (did you mean 'samples'?)")
    check(tmp_path, "scenario:\n  ros__parameters:\n    samples: -1\n",
          "scenario: samples: must be in [0, 1000000000], got -1")
    check(tmp_path, "scenario:\n  ros__parameters:\n    seed: x\n",
          "scenario: seed: must be an integer, got 'x'")
    check(tmp_path, "scenario:\n  ros__parameters:\n    stop_after_windows: 0\n",
          "scenario: stop_after_windows: must be in [1, 1000000], got 0")
    check(tmp_path, "scenario:\n  ros__parameters:\n    theta: abc\n",
          "scenario: theta: must be a number, got 'abc'")
    check(tmp_path, "scenario:\n  ros__parameters:\n    adaptor: 1\n",
          "scenario: adaptor: must be true or false, got 1")
    check(tmp_path, "scenario:\n  ros__parameters:\n    events:\n"
                    "      - {parameter: disturbance_scale, value: 0.7, at_sampel: 3}\n",
          "scenario: unknown parameter 'events[0].at_sampel' (did you mean 'events[0].at_sample'?)")
    check(tmp_path, "scenario:\n  ros__parameters:\n    events:\n"
                    "      - {parameter: flow, value: 0.7, at_sample: 3}\n",
          "scenario: events[0].parameter: only 'disturbance_scale' is supported, got 'flow'")
    check(tmp_path, "scenario:\n  ros__parameters:\n    events:\n"
                    "      - {parameter: disturbance_scale, value: 0.7}\n",
          "scenario: events[0]: give exactly one of at_sample, after_windows")
    check(tmp_path, "scenario:\n  ros__parameters:\n    events:\n"
                    "      - {parameter: disturbance_scale, value: 0.7, after_windows: -2}\n",
          "scenario: events[0].after_windows: must be >= 0, got -2")
    check(tmp_path, "scenario:\n  ros__parameters:\n    sweep:\n      point: 3\n",
          "scenario: unknown parameter 'sweep.point' (did you mean 'sweep.points'?)")


def test_the_file_that_breaks_the_merge_is_named(tmp_path):
    first = write(tmp_path, "safety_filter:\n  ros__parameters:\n    theta_max: 0.5\n", "a.yaml")
    second = write(tmp_path, "safety_filter:\n  ros__parameters:\n    theta_min: 0.4\n    theta: 0.45\n",
                   "b.yaml")
    third = write(tmp_path, "safety_filter:\n  ros__parameters:\n    theta_max: 0.3\n", "c.yaml")
    validate([BASE_CONFIG, first, second])
    bare = write(tmp_path, "safety_filter:\n  ros__parameters:\n    theta_min: 0.4\n", "b2.yaml")
    with pytest.raises(ConfigFileError,   # the base's theta 0.0 is now below theta_min
                       match=f"^{bare}: safety_filter: theta: 0.0 outside \\[0.4, 0.5\\]$"):
        validate([BASE_CONFIG, first, bare])
    with pytest.raises(ConfigFileError, match=f"^{third}: safety_filter: theta_min: 0.4 exceeds"):
        validate([BASE_CONFIG, first, second, third])


def test_load_config_validates(tmp_path):
    path = write(tmp_path, "controller:\n  ros__parameters:\n    gain: 0.1\n")
    with pytest.raises(ConfigFileError, match="unknown parameter 'gain'"):
        load_config(path)
    assert load_config(path, validate=False)["controller"]["gain"] == 0.1


@pytest.mark.ros
def test_cli_refuses_before_any_node_starts(tmp_path):
    path = write(tmp_path, "safety_filter:\n  ros__parameters:\n    horizn: 5\n")
    for cmd in (["run", "--scenario", "smoke", "--out", str(tmp_path / "r"), "--config", str(path)],
                ["experiment", "openloop-vs-feedback", "--out", str(tmp_path / "e"),
                 "--config", str(path)]):
        r = subprocess.run([sys.executable, "-m", "glyco_guard.cli", *cmd], cwd=REPO,
                           capture_output=True, text=True, timeout=120)
        # run: EX_USAGE (glyco_ros/exit_codes.py); the other commands keep argparse's 2
        assert r.returncode == (64 if cmd[0] == "run" else 2) and "Traceback" not in r.stderr, r.stderr
        assert r.stderr.strip().splitlines() == [
            f"glyco-guard {cmd[0] if cmd[0] == 'run' else ' '.join(cmd[:2])}: {path}: safety_filter: "
            "unknown parameter 'horizn' (did you mean 'horizon'?)"], r.stderr
        assert not (tmp_path / "r" / "logs").exists()


NODE_FILES = {"perfusion_sim": "perfusion_sim/node.py", "controller": "controller_node/node.py",
              "safety_filter": "safety_filter_node/node.py", "margin_adaptor": "margin_adaptor_node/node.py",
              "audit_recorder": "audit_recorder/node.py"}


@pytest.mark.parametrize("node", sorted(NODE_FILES))
def test_schema_matches_what_the_node_declares(node):
    """The node declares its package's table (the one the validator reads), and every name it still
    declares by hand is known to the validator (else a valid file would be refused)."""
    import re
    from glyco_guard.config_validation import _schemas
    source = (REPO / NODE_FILES[node]).read_text()
    declared = set(re.findall(r"declare(?:_parameter)?\(\s*(?:self,\s*)?\"([A-Za-z_]+)\"", source))
    known = set(_schemas()[node])
    assert declared <= known, f"{node} declares {sorted(declared - known)}, unknown to the validator"
    assert "declare_table(self, NODE_PARAMS" in source, f"{node} does not declare from its table"


# ------------------------------------------------------------- node keys as ROS 2 (rclpy) reads them

@pytest.mark.parametrize("key, nodes", [
    ("safety_filter", ("safety_filter",)),                       # glyco_guard's plain name
    ("/perfusion/safety_filter", ("safety_filter",)),            # fully qualified
    ("perfusion/safety_filter", ("safety_filter",)),             # rclpy adds the leading '/'
    ("/**/safety_filter", ("safety_filter",)),
    ("/*/safety_filter", ("safety_filter",)),                    # exactly one namespace level
    ("/**", NODE_NAMES), ("**", NODE_NAMES), ("/perfusion/*", NODE_NAMES), ("/**/*", NODE_NAMES),
    ("/safety_filter", ()),                                      # the root namespace: not ours
    ("/other/safety_filter", ()), ("/perfusion/sub/safety_filter", ()),
    ("/*", ()), ("/perfusion/safety_filt", ()), ("plant", ()),
    ("/perfusion/safety_*", ()),   # '*' only as a whole token ('/*'): as rclpy, no partial names
])
def test_node_keys_match_as_rclpy_matches_them(key, nodes):
    assert node_key_matches(key) == nodes


def test_fully_qualified_and_wildcard_keys_configure_the_node(tmp_path):
    path = write(tmp_path, "/perfusion/safety_filter:\n  ros__parameters:\n    horizon: 5\n"
                           "/**/controller:\n  ros__parameters:\n    gain_per_point: 0.1\n"
                           "/perfusion:\n  margin_adaptor:\n    ros__parameters:\n      settle_samples: 2\n"
                           "/perfusion/*:\n  ros__parameters:\n    seed: 7\n")
    cfg = load_config(path)
    assert cfg["safety_filter"]["horizon"] == 5 and cfg["controller"]["gain_per_point"] == 0.1
    assert cfg["margin_adaptor"]["settle_samples"] == 2
    assert all(cfg[n]["seed"] == 7 for n in NODE_NAMES)


def test_entries_apply_in_file_order_as_in_rclpy(tmp_path):
    later = write(tmp_path, "safety_filter:\n  ros__parameters:\n    horizon: 5\n"
                            "/**/safety_filter:\n  ros__parameters:\n    horizon: 4\n")
    assert load_config(later)["safety_filter"]["horizon"] == 4


def test_a_fully_qualified_key_is_checked_like_the_plain_name(tmp_path):
    check(tmp_path, "/perfusion/safety_filter:\n  ros__parameters:\n    horizn: 5\n",
          "/perfusion/safety_filter: unknown parameter 'horizn' (did you mean 'horizon'?)")
    check(tmp_path, "/perfusion/*:\n  ros__parameters:\n    horizon: 5\n",
          "/perfusion/*: unknown parameter 'horizon'")     # a wildcard block: keys every node takes


@pytest.mark.parametrize("key", ["/safety_filter", "/other_ns/safety_filter", "/perfusion/safety_filtr",
                                 "/*"])
def test_a_key_that_matches_none_of_the_runs_nodes_is_named(tmp_path, key):
    path = write(tmp_path, f"{key}:\n  ros__parameters:\n    horizon: 5\n")
    with pytest.raises(ConfigFileError, match=rf"{path}: unknown node '{re.escape(key)}'"):
        validate([BASE_CONFIG, path])


@pytest.mark.parametrize("text", ["", "# only a comment\n", "{}\n"])
def test_an_empty_params_file_is_refused_by_name(tmp_path, text):
    path = write(tmp_path, text)
    with pytest.raises(ConfigFileError, match=rf"{path}: empty parameter file"):
        load_config(path)
