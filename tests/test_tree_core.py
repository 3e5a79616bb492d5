"""Trees built from YAML run with the semantics users rely on (on the null backend)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import py_trees
import pytest

from funnels.behaviours import runner
from funnels.behaviours.cli import load_backend_config, main
from funnels.behaviours.errors import TreeError
from funnels.behaviours.loader import load_tree
from funnels.behaviours.registry import REGISTRY
from funnels.behaviours.spec import json_schema
from funnels.robots.base import NullBackend

GOOD = Path(__file__).parent / "good_trees"
REPO = Path(__file__).parent.parent


class RecordingLog:
    """Stands in for the tick log: remembers what the runner asked it to record."""

    path = None

    def __init__(self) -> None:
        self.ticks: list[tuple[int, float]] = []
        self.changes: list[dict] = []
        self.statuses: list[dict[str, str]] = []
        self.texts: list[str] = []

    def set_tree(self, root) -> None:
        self.root = root

    def begin_tick(self, tick: int, sim_time: float) -> None:
        self.ticks.append((tick, sim_time))

    def end_tick(self, root, changes) -> None:
        self.changes.append(dict(changes))
        self.statuses.append({n.name: n.status.value for n in root.iterate()})

    def text(self, entity: str, message: str, level: str = "INFO") -> None:
        self.texts.append(message)

    def close(self, summary=None) -> None:
        pass


def write(tmp_path: Path, text: str, name: str = "tree.yaml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def run_file(path: Path, **kwargs):
    built = load_tree(path, overrides=kwargs.pop("overrides", None))
    log = RecordingLog()
    backend = NullBackend(tick_period=kwargs.pop("tick_period", 0.1))
    result = runner.run(built, backend, log, **kwargs)
    return result, log, built


def test_every_structural_node_runs_to_success() -> None:
    result, log, built = run_file(GOOD / "all_nodes.yaml")
    assert result.status == "SUCCESS", result.reason
    assert result.report == {"n": 3, "done": True}
    assert "once" in log.texts
    names = [n.name for n in built.root.iterate()]
    assert len(names) == len(set(names)), "node names are unique"
    assert "pause.pause" in names, "subtree node names carry the instance prefix"


def test_subtree_instances_are_isolated_and_remapped() -> None:
    result, _, built = run_file(GOOD / "twice.yaml")
    assert result.status == "SUCCESS"
    assert result.report == {"a": True, "b": True}
    storage = py_trees.blackboard.Blackboard.storage
    # each instance keeps its own copy of the argument, under its own scope
    assert storage["/pause/seconds"] == 0.2
    assert storage["/pause_2/seconds"] == 1.0
    assert "/done" not in storage


def test_subtree_args_set_parameters_fixed_at_build_time(tmp_path: Path) -> None:
    """retry.attempts is built into the tree, not read from the blackboard: a subtree's
    "{attempts}" takes each instance's literal argument, or the file's default."""
    write(tmp_path, """
        name: tries
        args:
          attempts: {default: 2}
          tries: {required: true}
        root:
          retry:
            attempts: "{attempts}"
            child:
              sequence:
                - count: {key: "{tries}"}
                - fail: {reason: "never works"}
    """, name="tries.yaml")
    path = write(tmp_path, """
        name: t
        blackboard: {given: 0, default: 0}
        report: [given, default]
        root:
          sequence:
            memory: true
            children:
              - force_success: {child: {subtree: {file: tries.yaml, args: {attempts: 4, tries: "{given}"}}}}
              - force_success: {child: {subtree: {file: tries.yaml, args: {tries: "{default}"}}}}
    """)
    result, _, _ = run_file(path)
    assert result.status == "SUCCESS", result.reason
    assert result.report == {"given": 4, "default": 2}
    # A blackboard key has no value until the tree runs: refused, at the caller's line.
    bad = write(tmp_path, """
        name: t
        blackboard: {n: 3, tries: 0}
        root:
          subtree: {file: tries.yaml, args: {attempts: "{n}", tries: "{tries}"}}
    """, name="bad.yaml")
    with pytest.raises(TreeError) as err:
        load_tree(bad)
    assert [(Path(d.file).name, d.line) for d in err.value.diagnostics] == [("bad.yaml", 5)]
    assert "argument 'attempts' sets 'retry.attempts'" in err.value.diagnostics[0].message
    # A subtree file run on its own: a required argument used so has no value.
    write(tmp_path, """
        name: needs
        args: {attempts: {required: true}}
        root: {retry: {attempts: "{attempts}", child: {fail: {}}}}
    """, name="needs.yaml")
    with pytest.raises(TreeError, match="takes argument 'attempts', which has no value here"):
        load_tree(tmp_path / "needs.yaml")
    assert load_tree(tmp_path / "needs.yaml", overrides={"attempts": 5}).root.num_failures == 5


def test_timeout_reads_the_run_clock_not_the_wall_clock(tmp_path: Path) -> None:
    path = write(tmp_path, """
        name: t
        root:
          timeout:
            seconds: 1.0
            child: {wait: {seconds: 5}}
    """)
    start = time.monotonic()
    result, log, _ = run_file(path, tick_period=0.25)
    assert result.status == "FAILURE"
    assert "timed out" in result.reason
    assert 1.0 <= result.sim_time <= 1.5
    assert time.monotonic() - start < 2.0  # no wall-clock waiting
    assert [t for t, _ in log.ticks] == list(range(result.ticks))


def test_retry_reruns_a_failing_child_then_gives_up(tmp_path: Path) -> None:
    path = write(tmp_path, """
        name: t
        blackboard: {tries: 0}
        report: [tries]
        root:
          retry:
            attempts: 3
            child:
              sequence:
                - count: {key: "{tries}"}
                - fail: {reason: "never works"}
    """)
    result, _, _ = run_file(path)
    assert result.status == "FAILURE"
    assert result.report == {"tries": 3}
    assert "never works" in result.reason


def test_until_stops_as_soon_as_the_condition_holds(tmp_path: Path) -> None:
    path = write(tmp_path, """
        name: t
        blackboard: {steps: 0}
        report: [steps]
        root:
          until:
            condition: "steps * 2 >= 6"
            max_attempts: 10
            child: {count: {key: "{steps}"}}
    """)
    result, _, _ = run_file(path)
    assert result.status == "SUCCESS" and result.report == {"steps": 3}


def test_until_fails_after_max_attempts(tmp_path: Path) -> None:
    path = write(tmp_path, """
        name: t
        blackboard: {steps: 0}
        root:
          until:
            condition: "steps > 100"
            max_attempts: 4
            child: {count: {key: "{steps}"}}
    """)
    result, _, _ = run_file(path)
    assert result.status == "FAILURE"
    assert "not converged after 4 attempts" in result.reason


def test_set_overrides_win_over_the_file(tmp_path: Path) -> None:
    path = write(tmp_path, """
        name: t
        blackboard: {threshold: 10}
        root: {condition: "threshold < 5"}
    """)
    assert run_file(path)[0].status == "FAILURE"
    assert run_file(path, overrides={"threshold": 1})[0].status == "SUCCESS"


def test_selector_without_memory_rechecks_higher_priority(tmp_path: Path) -> None:
    path = write(tmp_path, """
        name: t
        blackboard: {ready: false}
        root:
          parallel:
            policy: success_on_one
            children:
              - sequence:
                  - wait: {seconds: 0.25}
                  - set: {key: "{ready}", value: true}
                  - running: {ticks: 100}
              - selector:
                  memory: false
                  children:
                    - condition: "ready"
                    - running: {name: busy, ticks: 100}
    """)
    result, log, _ = run_file(path)
    assert result.status == "SUCCESS"
    # 'busy' ran while not ready and was pre-empted (INVALID) once the condition held
    seen = [s["busy"] for s in log.statuses]
    assert "RUNNING" in seen and seen[-1] == "INVALID"


def test_one_status_per_node_per_tick_and_blackboard_changes() -> None:
    result, log, built = run_file(GOOD / "all_nodes.yaml")
    names = {n.name for n in built.root.iterate()}
    assert len(log.statuses) == result.ticks
    assert all(set(s) == names for s in log.statuses)
    assert log.changes[0]["/n"] == 0  # initial values show up in the first tick
    n_values = [c["/n"] for c in log.changes if "/n" in c]
    assert n_values == [0, 1, 2, 3]


def test_runtime_type_check_of_blackboard_inputs(tmp_path: Path) -> None:
    path = write(tmp_path, """
        name: t
        blackboard: {delay: "soon"}
        root: {wait: {seconds: "{delay}"}}
    """)
    result, _, _ = run_file(path)
    assert result.status == "FAILURE"
    assert "'delay' holds a str, but 'seconds' expects" in result.reason


def test_max_ticks_limit(tmp_path: Path) -> None:
    path = write(tmp_path, "name: t\nroot: {running: {ticks: 1000}}\n")
    result, _, _ = run_file(path, max_ticks=7)
    assert result.status == "LIMIT" and result.ticks == 7 and result.exit_code == 1


# ------------------------------------------------------------------------- CLI
def test_cli_exit_codes_and_summary(tmp_path: Path, capsys) -> None:
    ok = write(tmp_path, "name: ok\nreport: [x]\nroot: {set: {key: '{x}', value: 7}}\n", "ok.yaml")
    bad = write(tmp_path, "name: bad\nroot: {fail: {reason: nope}}\n", "bad.yaml")
    assert main(["run", str(ok), "--backend", "null", "--no-log"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("ok: SUCCESS") and "x=7" in out
    assert main(["run", str(bad), "--backend", "null", "--no-log"]) == 1
    assert "FAILURE (fail: nope)" in capsys.readouterr().out
    assert main(["run", str(tmp_path / "missing.yaml"), "--backend", "null", "--no-log"]) == 2
    assert main(["run", str(ok), "--backend", "nope", "--no-log"]) == 2
    assert "unknown backend 'nope'" in capsys.readouterr().err
    assert main(["run", str(ok), "--backend", "null", "--no-log", "--set", "1x=2"]) == 2


def test_bad_command_line_values_are_one_line_before_any_work(tmp_path: Path, capsys) -> None:
    ok = write(tmp_path, "name: ok\nroot: {succeed: }\n", "ok.yaml")
    for seed in ("-1", "4294967296", "x"):  # numpy refuses these deep in a run, with a traceback
        with pytest.raises(SystemExit) as stop:
            main(["run", str(ok), "--backend", "null", "--no-log", "--seed", seed])
        assert stop.value.code == 2
        assert f"argument --seed: expected a whole number from 0 to 4294967295, got '{seed}'" in capsys.readouterr().err
    assert main(["run", str(ok), "--backend", "null", "--no-log", "--seed", "4294967295"]) == 0
    capsys.readouterr()
    for backend in ("ur5", "ur5-sim"):  # not the backend class's missing-argument TypeError
        assert main(["run", str(ok), "--backend", backend, "--no-log"]) == 2
        assert capsys.readouterr().err.strip() == (f"funnels: backend '{backend}' needs --config FILE, its robot "
                                                   "config (examples/robot.yaml is one to copy)")
    assert main(["train", "keypoints", "--out", str(tmp_path / "k.pt"), "--category", "socks"]) == 2
    assert "funnels: --category: no keypoints are defined for category 'socks' (known: shirt," in capsys.readouterr().err
    assert not (tmp_path / "k.pt").exists()


def test_backend_config_errors_point_at_the_line(tmp_path: Path, capsys) -> None:
    ok = write(tmp_path, "name: ok\nroot: {succeed: }\n", "ok.yaml")
    config = write(tmp_path, "tick_period: 0.2\ntick_perod: 3\n", "null.yaml")
    assert main(["run", str(ok), "--backend", "null", "--config", str(config), "--no-log"]) == 2
    err = capsys.readouterr().err
    assert "null.yaml:2:1: backend 'null' has no setting 'tick_perod' (did you mean 'tick_period'?)" in err
    nested = write(tmp_path, "image_size: 64\nworld:\n  material: {mass: 0.2, fricton: 0.5}\n", "sim.yaml")
    with pytest.raises(TreeError) as err:
        load_backend_config(nested, "sim")
    assert "sim.yaml:3:25: 'world.material' has no setting 'fricton' (did you mean 'friction'?)" in str(err.value)
    # Values the backend refuses are named at their line before any episode builds one.
    for text, where, message in (
            ("image_size: 64\npick_place_substeps: 0\n", "2:22", "'pick_place_substeps': expected a whole number >= 1, got 0"),
            ("dual_pick_place_coarse_phases: [lift, carying]\n", "1:32",
             "'dual_pick_place_coarse_phases': expected a list of pick&place phases"),
            ("world:\n  material: 0.5\n", "2:13", "'world.material': expected a mapping of Material settings, got float"),
            ("world:\n  time_step: fast\n", "2:14", "'world.time_step': expected a number, got 'fast'"),
            ("world:\n  time_step: 0.01\n", "2:14", "'world.time_step': expected a step in (0, 1/240] s"),
            ("world: {table_half: 0.8}\n", "1:21", "'world.table_half': expected 2 numbers, got 0.8"),
            ("wrld: {}\n", "1:1", "backend 'sim' has no setting 'wrld' (did you mean 'world'?)")):
        with pytest.raises(TreeError) as err:
            load_backend_config(write(tmp_path, text, "values.yaml"), "sim")
        assert f"values.yaml:{where}: {message}" in str(err.value)
    good = write(tmp_path, "world:\n  lift_out_of_solids: true\n  material: {friction: 0.5}\n", "good.yaml")
    assert load_backend_config(good, "sim") == {"world": {"lift_out_of_solids": True, "material": {"friction": 0.5}}}


def test_ctrl_c_terminates_running_behaviours_and_exits_130(tmp_path: Path) -> None:
    tree = write(tmp_path, """
        name: long
        root:
          sequence:
            - log: {message: started}
            - wait: {seconds: 100000}
    """)
    code = textwrap.dedent(f"""
        import sys, time
        from funnels.behaviours.builtin import Wait
        original = Wait.on_update
        def slow(self):
            time.sleep(0.01)
            return original(self)
        def terminate(self, status):
            print("terminated", status.value, flush=True)
        Wait.on_update = slow
        Wait.on_terminate = terminate
        from funnels.behaviours.cli import main
        print("ready", flush=True)
        sys.exit(main(["run", r"{tree}", "--backend", "null", "--no-log", "--tick-period", "0.001"]))
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "terminated INVALID" in out
    assert "INTERRUPTED" in out


def test_list_shows_every_node_with_parameters(capsys) -> None:
    assert main(["list", "--json"]) == 0
    entries = {e["name"]: e for e in json.loads(capsys.readouterr().out)}
    for name in ["sequence", "selector", "parallel", "retry", "repeat", "timeout", "until", "inverter",
                 "force_success", "force_failure", "one_shot", "condition", "subtree", "wait", "set"]:
        assert name in entries
    wait = {p["name"]: p for p in entries["wait"]["params"]}
    assert wait["seconds"]["default"] == 1.0 and wait["seconds"]["port"] == "input"


def test_schema_validates_good_trees_and_rejects_typos() -> None:
    jsonschema = pytest.importorskip("jsonschema")
    import yaml

    schema = json_schema(REGISTRY)
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    for path in GOOD.glob("**/*.yaml"):
        assert not list(validator.iter_errors(yaml.safe_load(path.read_text()))), path
    assert list(validator.iter_errors({"name": "t", "root": {"wiat": {"seconds": 1}}}))
    assert list(validator.iter_errors({"name": "t", "root": {"wait": {"secs": 1}}}))


def test_committed_schema_is_current() -> None:
    committed = REPO / "trees" / "funnels.schema.json"
    assert json.loads(committed.read_text()) == json.loads(json.dumps(json_schema(REGISTRY), default=str)), (
        "trees/funnels.schema.json is stale: run `funnels schema`"
    )


def test_tree_files_point_editors_at_the_schema() -> None:
    for path in (REPO / "trees").glob("**/*.yaml"):
        head = path.read_text().splitlines()[0]
        assert head.startswith("# yaml-language-server: $schema="), path
        target = (path.parent / head.split("=", 1)[1].strip()).resolve()
        assert target == (REPO / "trees" / "funnels.schema.json").resolve(), path


def test_third_party_behaviours_register_through_entry_points(tmp_path: Path) -> None:
    """A package that declares a `funnels.behaviours` entry point adds nodes, no edits here."""
    pkg = tmp_path / "site"
    (pkg / "my_skills").mkdir(parents=True)
    (pkg / "my_skills" / "__init__.py").write_text(textwrap.dedent("""
        from funnels.behaviours.behaviour import FunnelsBehaviour
        from funnels.behaviours.registry import register

        @register("wave_hello")
        class WaveHello(FunnelsBehaviour):
            '''Say hello, then SUCCESS.'''
    """))
    dist = pkg / "my_skills-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-skills\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[funnels.behaviours]\nmy_skills = my_skills\n")
    tree = write(tmp_path, "name: t\nroot: {wave_hello: }\n")
    env = dict(os.environ, PYTHONPATH=str(pkg))
    out = subprocess.run([sys.executable, "-m", "funnels.behaviours.cli", "run", str(tree), "--backend", "null",
                          "--no-log"], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "t: SUCCESS" in out.stdout


def test_every_shipped_tree_validates(capsys) -> None:
    trees = sorted(str(p) for p in (REPO / "trees").glob("**/*.yaml"))
    assert main(["validate", *trees]) == 0, capsys.readouterr().err


def test_the_readmes_own_task_is_the_shipped_two_poses_tree(tmp_path: Path) -> None:
    """README "Writing your own task" shows trees/two_poses.yaml as it is (the test above
    validates it), and the errors it quotes for two typos are what the loader says."""
    section = (REPO / "README.md").read_text().split("### Writing your own task", 1)[1]
    shown = section.split("```yaml\n", 1)[1].split("```", 1)[0]
    assert shown == (REPO / "trees" / "two_poses.yaml").read_text()
    after = section.split("```yaml\n", 1)[1].split("```", 1)[1]  # the text after the tree
    quoted = after.split("```\n", 2)[1].strip().splitlines()
    broken = shown.replace("- reset_garment", "- reset_garmnet").replace(
        'until: {iou: 0.75}, metrics: "{turned}"', 'untill: {iou: 0.75}, metrics: "{turned}"')
    shutil.copytree(REPO / "trees" / "subtrees", tmp_path / "subtrees")
    (tmp_path / "two_poses.yaml").write_text(broken)
    with pytest.raises(TreeError) as exc:
        load_tree(tmp_path / "two_poses.yaml")
    said = [str(d).split("two_poses.yaml:", 1)[1] for d in exc.value.diagnostics]
    assert said == [line.split("two_poses.yaml:", 1)[1] for line in quoted]


def _package_errors() -> list[BaseException]:
    from funnels.behaviours.behaviour import BehaviourCrashed
    from funnels.behaviours.conditions import ExpressionError, MissingKey
    from funnels.behaviours.decorators import ConditionError
    from funnels.behaviours.errors import Diagnostic
    from funnels.robots.ur5.config import ConfigError

    where = [Diagnostic("trees/t.yaml", 3, 7, "unknown node type 'flign'")]
    return [BehaviourCrashed("fold_half", ValueError("no cloth")), TreeError(where), ConfigError(where),
            ConditionError("trees/t.yaml:9:5", "name 'x' is not defined"), ExpressionError("bad token", 4),
            MissingKey("no key 'fold'", 0)]


@pytest.mark.parametrize("error", _package_errors(), ids=lambda e: type(e).__name__)
def test_errors_cross_to_another_process_intact(error: BaseException) -> None:
    """Benches and `funnels eval` run episodes in worker processes: an error raised there
    comes back whole (before, a crashed behaviour's error could not be unpickled, and the
    multiprocessing pool waiting for it hung for ever)."""
    import pickle

    back = pickle.loads(pickle.dumps(error))
    assert type(back) is type(error) and str(back) == str(error)
    assert {k: str(v) for k, v in vars(back).items()} == {k: str(v) for k, v in vars(error).items()}
