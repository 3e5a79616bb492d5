"""canonicalize_align in the simulator, and the expert's refusal off the simulator."""

from __future__ import annotations

import csv
import json
import textwrap
from pathlib import Path
from typing import Callable

import numpy as np
import py_trees
import pytest
import yaml

from funnels.behaviours import runner
from funnels.behaviours.loader import load_tree
from funnels.behaviours.tick_log import NullLog
from funnels.robots.base import DoneMotion, Fling, MotionStatus, NullBackend, PickPlace, PrivilegedStateMissing, Pose2D
from funnels.skills.policies.expert import ExpertPolicy

ROOT = Path(__file__).resolve().parents[1]


def tree(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "t.yaml"
    path.write_text(textwrap.dedent(body))
    return path


def run_in_sim(path: Path) -> tuple[runner.RunResult, list]:
    """Run the tree on a fresh sim backend; also returns the actions that ran (a refused
    one is replaced by the next)."""
    from funnels.robots.sim.backend import SimBackend

    backend = SimBackend()
    started: list = []
    start_motion = backend.start
    backend.start = lambda action: (started.append(action), start_motion(action))[1]
    try:
        return runner.run(load_tree(path), backend, NullLog()), started
    finally:
        backend.close()


def stand_in_tasks(path: Path, n: int) -> Path:
    """A task file of ``n`` flat shirts, each already at its goal: no physics behind it,
    for tests whose episodes are stand-ins (simulating here would change what later
    tests' pybullet does in this process)."""
    from funnels.robots.sim.garments import make_garment
    from funnels.robots.sim.tasks import Task, save_tasks

    flat = [make_garment("shirt", i).vertices for i in range(n)]
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_tasks([Task("shirt", i, "canonical", "train", v, (0.0, 0.0, 0.0), v) for i, v in enumerate(flat)],
                      path)


@pytest.fixture(scope="module")
def easy_task_file(tmp_path_factory) -> str:
    from funnels.robots.sim.tasks import generate_tasks, save_tasks

    path = tmp_path_factory.mktemp("tasks") / "easy.npz"
    save_tasks(generate_tasks("shirt", "easy", "test", 1, seed=3), path)
    return str(path)


@pytest.mark.slow
def test_canonicalize_align_improves_iou_on_an_easy_task(tmp_path: Path, easy_task_file: str) -> None:
    path = tree(tmp_path, f"""
        name: funnel_easy
        root:
          sequence:
            - reset_garment: {{tasks: "{easy_task_file}", index: 0}}
            - canonicalize_align: {{max_steps: 3, until: {{iou: 0.95}}, metrics: "{{funnel}}"}}
    """)
    result, started = run_in_sim(path)
    funnel = py_trees.blackboard.Blackboard.storage["/funnel"]
    history = funnel["history"]
    ious = [round(m["iou"], 3) for m in history]
    assert len(history) >= 2, result.reason
    start, best = history[0]["iou"], max(m["iou"] for m in history[1:])
    assert best > start + 0.05, ious
    # refling_after 1: a step that did not beat the best IoU by 0.01 is followed by a fling.
    assert len(started) == len(history) - 1, (started, ious)
    for k in range(1, len(started)):
        if history[k]["iou"] <= max(m["iou"] for m in history[:k]) + 0.01:
            assert isinstance(started[k], Fling), (k, ious, [type(a).__name__ for a in started])
    for m in history:  # the paper's vertex metrics come with every step on the sim
        assert {"r_unf", "r_c", "r_a", "r_ca", "coverage"} <= set(m)


@pytest.mark.slow
@pytest.mark.parametrize("fling_on_retry", [True, False])
def test_a_retry_after_a_later_failure_flings_even_when_converged(tmp_path: Path, easy_task_file: str,
                                                                    fling_on_retry: bool) -> None:
    """trees/subtrees/funnel_keypoints.yaml retries the funnel when the keypoints are not
    found on a garment that met ``until``: the retry must change the garment (a fling),
    not report the same converged state again."""
    path = tree(tmp_path, f"""
        name: refunnel
        root:
          sequence:
            - reset_garment: {{tasks: "{easy_task_file}", index: 0}}
            - retry:
                attempts: 2
                child:
                  sequence:
                    - canonicalize_align: {{until: {{iou: 0.0}}, max_steps: 2, metrics: "{{funnel}}",
                                            fling_on_retry: {str(fling_on_retry).lower()}}}
                    - condition: {{name: acted, expr: "funnel.steps >= 1"}}
    """)
    result, started = run_in_sim(path)
    if fling_on_retry:
        assert result.status == "SUCCESS", result.reason
        # The retry's first action is the fling (if the arms cannot reach it, the skill
        # recentres the garment and flings then, as after any refused fling).
        assert started and type(started[0]).__name__ == "Fling", started
    else:  # converged at once both times: nothing moved, the condition failed twice
        assert result.status == "FAILURE" and started == []


class _FlingsOutOfReach(NullBackend):
    """Refuses flings until a drag has brought the garment closer (it lies beyond the
    arms' fling reach); other actions run."""

    def observe(self):
        obs = super().observe()
        gx, gy = np.meshgrid(np.linspace(-0.3, 0.3, 7), np.linspace(-0.25, 0.25, 6))
        ids = np.arange(gx.size).reshape(gx.shape)
        a, b, c, d = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel(), ids[1:, :-1].ravel(), ids[1:, 1:].ravel()
        obs.truth = {"goal_vertices": np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)], "goal_pose": (0.0, 0.0, 0.0),
                     "triangles": np.r_[np.c_[a, b, c], np.c_[b, d, c]]}
        return obs

    def start(self, action):
        from funnels.robots.base import DoneMotion, MotionStatus

        if isinstance(action, Fling) and not any(isinstance(a, PickPlace) for a in self.actions):
            self.actions.append(action)
            return DoneMotion(MotionStatus.FAILURE, "Fling: out of reach")
        return super().start(action)


class RecordingPolicy:
    """Flings when only flings are allowed, else drags; remembers what each call allowed."""

    name = "recording"
    last_info: dict = {}
    allowed: list = []

    def act(self, obs, target, *, primitives=("fling", "pick_place"), **_):
        RecordingPolicy.allowed.append(tuple(primitives))
        if "pick_place" not in primitives:
            return Fling(left=(-0.1, 0.2, 0.0), right=(0.1, 0.2, 0.0))
        return PickPlace(pick=(0.0, 0.0, 0.0), place=(0.0, 0.1, 0.0))


def test_a_retry_whose_fresh_fling_is_refused_may_recentre(tmp_path: Path, monkeypatch) -> None:
    """After the retry's fresh fling is refused, the policy gets every primitive again (an
    out-of-reach fling is followed by a recentring drag) instead of three refused flings
    ending the retry; the fling still comes before the retry may stop."""
    from funnels.skills.policies import _POLICIES

    monkeypatch.setitem(_POLICIES, "recording", f"{__name__}:RecordingPolicy")
    monkeypatch.setattr(RecordingPolicy, "allowed", [])
    path = tree(tmp_path, """
        name: refunnel
        root:
          retry:
            attempts: 2
            child:
              sequence:
                - canonicalize_align: {until: {iou: 0.0}, max_steps: 3, policy: recording, metrics: "{funnel}"}
                - condition: {name: acted, expr: "funnel.steps >= 1"}
    """)
    backend = _FlingsOutOfReach()
    result = runner.run(load_tree(path), backend, NullLog())
    assert result.status == "SUCCESS", result.reason
    assert RecordingPolicy.allowed == [("fling",), ("fling", "pick_place"), ("fling",)]
    assert [type(a).__name__ for a in backend.actions] == ["Fling", "PickPlace", "Fling"]


class _RefusesFirst(_FlingsOutOfReach):
    """Refuses the first ``refuse`` actions before anything moves; ``moved``: the cloth
    lies elsewhere once those are refused (its image changes), as if something else moved it."""

    def __init__(self, refuse: int, moved: bool = False) -> None:
        super().__init__()
        self.refuse, self.moved = refuse, moved

    def observe(self):
        obs = super().observe()
        n = obs.rgb.shape[0]
        shift = n // 4 if self.moved and len(self.actions) >= self.refuse else 0
        obs.rgb[n // 4 + shift: n // 2 + shift, n // 4: n // 2] = (200, 30, 30)  # the cloth, on a black table
        return obs

    def start(self, action):
        from funnels.robots.base import DoneMotion, MotionStatus

        self.actions.append(action)
        if len(self.actions) <= self.refuse:
            return DoneMotion(MotionStatus.FAILURE, f"{type(action).__name__}: refused")
        return NullBackend.start(self, action)


class RefusalsSeen:
    """Drags (flings when only flings are allowed); remembers how many refusals each call was told."""

    name = "refusals_seen"
    last_info: dict = {}
    told: list = []

    def act(self, obs, target, *, primitives=("fling", "pick_place"), refused=(), **_):
        RefusalsSeen.told.append(len(refused))
        if "pick_place" not in primitives:
            return Fling(left=(-0.1, 0.2, 0.0), right=(0.1, 0.2, 0.0))
        return PickPlace(pick=(0.0, 0.0, 0.0), place=(0.0, 0.1, 0.0))


@pytest.mark.parametrize("moved", [False, True])
def test_a_retry_after_three_refusals_starts_knowing_them_while_the_cloth_lies_as_refused(
        tmp_path: Path, monkeypatch, moved: bool) -> None:
    """The first run ends on three refused drags; the retry's first action is chosen knowing
    them (else its first fling repeated the last refused one, on the folding table), and a
    fresh count of refusals; once an action runs, or when the cloth was moved, it is told none."""
    from funnels.skills.policies import _POLICIES

    monkeypatch.setitem(_POLICIES, "refusals_seen", f"{__name__}:RefusalsSeen")
    monkeypatch.setattr(RefusalsSeen, "told", [])
    path = tree(tmp_path, """
        name: refunnel
        report: [funnel.attempt]
        root:
          retry:
            attempts: 2
            child:
              canonicalize_align: {until: {iou: 1.0}, max_steps: 2, policy: refusals_seen, metrics: "{funnel}",
                                   refling_after: null}
    """)
    backend = _RefusesFirst(3, moved=moved)
    result = runner.run(load_tree(path), backend, NullLog())
    assert "not converged after 2 steps" in result.reason  # the retry ran its two steps: its count began at 0
    assert result.report["funnel.attempt"] == 2  # the metrics say which attempt wrote them
    first_run, retry = RefusalsSeen.told[:3], RefusalsSeen.told[3:]
    assert first_run == [0, 1, 2]
    assert retry == ([0, 0] if moved else [3, 0])


def test_without_a_goal_the_skill_fails_with_the_reason(tmp_path: Path) -> None:
    path = tree(tmp_path, """
        name: t
        root: {canonicalize_align: {max_steps: 2}}
    """)
    result = runner.run(load_tree(path), NullBackend(), NullLog())
    assert result.status == "FAILURE"
    assert "gives no goal shape" in result.reason


def test_expert_needs_privileged_state() -> None:
    obs = NullBackend().observe()
    with pytest.raises(PrivilegedStateMissing, match="the expert policy needs the simulator's privileged state"):
        ExpertPolicy().act(obs, Pose2D())


def test_unknown_policy_is_a_tree_error(tmp_path: Path) -> None:
    from funnels.behaviours.errors import TreeError

    path = tree(tmp_path, "name: t\nroot: {canonicalize_align: {policy: oracle}}\n")
    with pytest.raises(TreeError, match="'canonicalize_align.policy' expects a policy name"):
        load_tree(path)


def test_bad_policy_options_are_a_tree_error_at_their_line(tmp_path: Path, monkeypatch) -> None:
    """A typo in a learned policy's options is found when the tree loads (`funnels
    validate`), on one line, not when the run reaches the node; a shipped checkpoint is
    found by its name from any directory."""
    from funnels.behaviours.errors import TreeError

    head = "name: t\nroot:\n  sequence:\n    - wait: {seconds: 0}\n    - canonicalize_align:\n"
    cases = [("{value_maps: {checkpoint: funnel_shirt.pt, alfa: 0.3}}", "unknown option 'alfa'"),
             ("{value_maps: {checkpoint: funnel_shirt.pt, alpha: 2}}", "alpha: Input should be less than or equal to 1, found 2"),
             ("{value_maps: {checkpoint: nowhere.pt}}", "checkpoint nowhere.pt: no such file"),
             ("{value_maps: {variant: compact, resolution: 60}}", "resolution 60 is not divisible by 16"),
             ("{expert: {no_such_option: 1}}", "policy 'expert': got an unexpected keyword argument 'no_such_option'")]
    monkeypatch.chdir(tmp_path)  # not the repository: the shipped checkpoint by name
    for policy, said in cases:
        path = tree(tmp_path, head + f"        policy: {policy}\n")
        with pytest.raises(TreeError, match=r"t\.yaml:6:17: 'canonicalize_align\.policy'") as err:
            load_tree(path)
        assert said in str(err.value) and "\n" not in str(err.value).strip(), str(err.value)
    load_tree(tree(tmp_path, head + "        policy: {value_maps: {checkpoint: funnel_shirt.pt, alpha: 0.4}}\n"))


def test_a_funnel_evaluation_stopped_half_way_goes_on_where_it_stopped(tmp_path: Path, monkeypatch, capsys) -> None:
    """`funnels eval funnel --out DIR --resume` (and bench/funnel_table.py): the episodes
    are saved as each finishes, so Ctrl-C keeps them; a resumed run runs only the others,
    and refuses a folder of another run rather than mixing two in one table."""
    from funnels.skills import evaluate

    tasks = str(stand_in_tasks(tmp_path / "tasks.npz", 3))
    ran: list[int] = []
    stop_at = [2]  # Ctrl-C while this task runs

    def episode(path: str, index: int, **settings) -> evaluate.EpisodeResult:
        if index in stop_at:
            raise KeyboardInterrupt
        ran.append(index)
        return evaluate.EpisodeResult(index, [{"iou": 0.5}, {"iou": 0.6 + index / 10}], 1.0)

    monkeypatch.setattr(evaluate, "run_funnel_episode", episode)
    out = tmp_path / "row"
    with pytest.raises(KeyboardInterrupt):
        evaluate.evaluate_funnel(tasks, workers=0, out=out, steps=10)
    assert ran == [0, 1] and not list(out.glob("*.tmp"))
    with pytest.raises(ValueError, match="holds another run .*episode"):
        evaluate.evaluate_funnel(tasks, workers=0, out=out, resume=True, steps=5)
    stop_at.clear()
    ran.clear()
    results = evaluate.evaluate_funnel(tasks, workers=0, out=out, resume=True, steps=10)
    assert ran == [2] and [r.index for r in results] == [0, 1, 2]
    # Progress in a log file (stderr is no terminal here): one line per episode.
    assert "funnels eval: 1/1 episodes" in capsys.readouterr().err
    assert [r.final()["iou"] for r in results] == pytest.approx([0.6, 0.7, 0.8])
    ran.clear()
    evaluate.evaluate_funnel(tasks, workers=0, out=out, steps=10)  # no resume: all again
    assert ran == [0, 1, 2]
    # The code moves on: a finished run is kept as it is, an unfinished one is refused.
    from funnels.robots.sim import reference

    monkeypatch.setattr(reference, "code_version", lambda: "a later version")
    ran.clear()
    kept = evaluate.evaluate_funnel(tasks, workers=0, out=out, resume=True, steps=10)
    assert ran == [] and [r.final()["iou"] for r in kept] == pytest.approx([0.6, 0.7, 0.8])
    with pytest.raises(ValueError, match="3 episodes of an unfinished run at another code version"):
        evaluate.read_results(out, evaluate.run_key(tasks, {"steps": 10}), finished={0, 1, 2, 3})


def stub_funnel_episodes(monkeypatch) -> list[tuple[int, dict]]:
    """Stand-in episodes for `funnels eval funnel` (no physics): each records its task
    index and settings here."""
    from funnels.skills import evaluate

    calls: list[tuple[int, dict]] = []

    def episode(path: str, index: int, **settings) -> evaluate.EpisodeResult:
        calls.append((index, settings))
        return evaluate.EpisodeResult(index, [{"iou": 0.5}], 1.0)

    monkeypatch.setattr(evaluate, "run_funnel_episode", episode)
    return calls


def test_eval_funnel_refling_after_reaches_the_skill_and_a_bad_one_is_one_line(tmp_path: Path, monkeypatch,
                                                                               capsys) -> None:
    """`--refling-after never` lets a learned policy choose every primitive (the skill's
    default forces a fling after a step without a better IoU); it is part of the run's key."""
    from funnels.behaviours import cli
    from funnels.skills import evaluate

    text = evaluate.FUNNEL_TREE.format(target="{}", tasks="t.npz", index=0, until="{iou: null}", steps=3,
                                       policy='"expert"', primitives="both", skill="\n        refling_after: null")
    node = yaml.safe_load(text)["root"]["sequence"][1]["canonicalize_align"]
    assert node["refling_after"] is None and node["max_steps"] == 3
    evaluate.tree_from_text(text, "episode")  # validates
    tasks = str(stand_in_tasks(tmp_path / "tasks.npz", 2))
    calls = stub_funnel_episodes(monkeypatch)
    assert cli.main(["eval", "funnel", "--tasks", tasks, "--workers", "0", "--refling-after", "never",
                     "--out", str(tmp_path / "never")]) == 0
    assert cli.main(["eval", "funnel", "--tasks", tasks, "--workers", "0", "--out", str(tmp_path / "skill")]) == 0
    assert [s.get("refling_after", "absent") for _, s in calls] == [None, None, "absent", "absent"]
    never = json.loads((tmp_path / "never" / "episodes.json").read_text())["run"]["episode"]
    assert never["refling_after"] is None  # another run than the default's
    capsys.readouterr()
    assert cli.main(["eval", "funnel", "--tasks", tasks, "--refling-after", "0"]) == 2
    assert "--refling-after: expected a whole number of steps >= 1 or 'never', got '0'" in capsys.readouterr().err


def test_an_evaluation_can_run_chosen_tasks_again(tmp_path: Path, monkeypatch, capsys) -> None:
    """`funnels eval funnel|fold --only 2,0`: those tasks only (a task that went wrong in a
    table, run again alone); an index the file does not hold is bad input, before anything runs."""
    from funnels.behaviours import cli

    tasks = str(stand_in_tasks(tmp_path / "tasks.npz", 3))
    calls = stub_funnel_episodes(monkeypatch)
    assert cli.main(["eval", "funnel", "--tasks", tasks, "--only", "2,0", "--workers", "0",
                     "--out", str(tmp_path / "out")]) == 0
    assert [i for i, _ in calls] == [0, 2]
    assert [r["task"] for r in csv.DictReader((tmp_path / "out" / "episodes.csv").open())] == ["0", "0", "2", "2"]
    # Into the same folder with --resume: the others stay in it.
    assert cli.main(["eval", "funnel", "--tasks", tasks, "--only", "1", "--workers", "0", "--resume",
                     "--out", str(tmp_path / "out")]) == 0
    assert [i for i, _ in calls] == [0, 2, 1]
    assert [r["task"] for r in csv.DictReader((tmp_path / "out" / "episodes.csv").open())][::2] == ["0", "1", "2"]
    capsys.readouterr()
    for command in ("funnel", "fold"):
        assert cli.main(["eval", command, "--tasks", tasks, "--only", "1,3", "--workers", "0",
                         "--out", str(tmp_path / command)]) == 2
        assert "task indices [1, 3] are not all in" in capsys.readouterr().err
        with pytest.raises(SystemExit):
            cli.main(["eval", command, "--tasks", tasks, "--only", "one"])
        assert "--only: expected comma-separated task indices (e.g. 5,7,9), got 'one'" in capsys.readouterr().err
    assert [i for i, _ in calls] == [0, 2, 1]  # nothing more ran


def funnel_table_on_two_stand_ins(tmp_path: Path, out: Path, monkeypatch) -> Callable[..., None]:
    """``table(*flags)`` runs bench/funnel_table.py's main on two stand-in hard shirts, in
    this process, hard rows only, into ``out``."""
    import importlib.util
    import sys

    stand_in_tasks(tmp_path / "tasks" / "shirt_hard_test_2_s0.npz", 2)
    spec = importlib.util.spec_from_file_location("funnel_table", ROOT / "bench" / "funnel_table.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    def table(*extra: str) -> None:
        monkeypatch.setattr(sys, "argv", ["funnel_table.py", "--n", "2", "--workers", "0", "--kinds", "hard",
                                          "--categories", "", "--tasks-dir", str(tmp_path / "tasks"),
                                          "--out", str(out), "--images", str(tmp_path / "images"), *extra])
        bench.main()

    return table


def test_the_funnel_table_sets_an_unfinished_row_of_older_code_aside_when_asked(tmp_path: Path, monkeypatch,
                                                                               capsys) -> None:
    """bench/funnel_table.py: a row left unfinished at another code version stops the
    table with the way out; --set-aside-stale keeps those episodes in <row>.stale-<code>
    and runs the row again."""
    from funnels.robots.sim import reference
    from funnels.skills import evaluate

    stop_at = [1]

    def episode(path: str, index: int, **settings) -> evaluate.EpisodeResult:
        if index in stop_at:
            raise KeyboardInterrupt
        return evaluate.EpisodeResult(index, [{"iou": 0.5}, {"iou": 0.7}], 1.0)

    monkeypatch.setattr(evaluate, "run_funnel_episode", episode)
    out = tmp_path / "table"
    table = funnel_table_on_two_stand_ins(tmp_path, out, monkeypatch)

    monkeypatch.setattr(reference, "code_version", lambda: "version-one")
    with pytest.raises(KeyboardInterrupt):
        table()  # the first row (both primitives) stops half way
    stop_at.clear()
    monkeypatch.setattr(reference, "code_version", lambda: "version-two")
    with pytest.raises(SystemExit, match="unfinished run at another code version.*--set-aside-stale"):
        table()
    table("--set-aside-stale")
    printed = capsys.readouterr().out
    aside = out / "shirt_hard_both.stale-version-on"
    assert f"moved to {aside}" in printed and printed.strip().splitlines()[-1].startswith("summary: 3 rows")
    assert len(json.loads((aside / "episodes.json").read_text())["episodes"]) == 1  # kept, not lost
    redone = json.loads((out / "shirt_hard_both" / "episodes.json").read_text())
    assert redone["run"]["code"] == "version-two" and len(redone["episodes"]) == 2


def test_the_funnel_table_gives_a_learned_policy_rows_of_its_own(tmp_path: Path, monkeypatch, capsys) -> None:
    """bench/funnel_table.py --policy value_maps:CKPT: its rows are named after the
    policy (next to the expert's, not mixed in), the policy reaches the episodes as a
    spec, and a checkpoint trained again at the same path is another run."""
    import shutil

    from funnels.skills import evaluate

    checkpoint = tmp_path / "demo.pt"
    shutil.copy(ROOT / "skills" / "checkpoints" / "funnel_shirt.pt", checkpoint)
    policies: list = []

    def episode(path: str, index: int, **settings) -> evaluate.EpisodeResult:
        policies.append(settings["policy"])
        return evaluate.EpisodeResult(index, [{"iou": 0.5}, {"iou": 0.4}], 1.0)

    monkeypatch.setattr(evaluate, "run_funnel_episode", episode)
    out = tmp_path / "table"
    table = funnel_table_on_two_stand_ins(tmp_path, out, monkeypatch)

    monkeypatch.chdir(tmp_path)  # the checkpoint by a relative path
    table("--policy", "value_maps:demo.pt", "--primitives", "both")
    assert [p.name for p in out.iterdir()] == ["shirt_hard_both_value_maps-demo"]
    # The workers get it by its absolute path, the row's key as given (another checkout resumes it).
    assert policies == [{"value_maps": {"checkpoint": str(checkpoint.resolve())}}] * 2
    stored = json.loads((out / "shirt_hard_both_value_maps-demo" / "episodes.json").read_text())["run"]
    assert stored["episode"]["policy"] == {"value_maps": {"checkpoint": "demo.pt"}}
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    assert summary.startswith("summary: 1 rows, 2 tasks each") and "value_maps-demo on hard shirts: final IoU 0.400" in summary
    checkpoint.write_bytes(checkpoint.read_bytes() + b"retrained")
    with pytest.raises(SystemExit, match=r"holds another run \(its checkpoint differ"):
        table("--policy", "value_maps:demo.pt", "--primitives", "both")
    with pytest.raises(SystemExit, match="--primitives: expected some of both, fling, pick_place, found flung"):
        table("--primitives", "flung")
    checkpoint.unlink()
    capsys.readouterr()
    with pytest.raises(SystemExit) as exited:  # argparse's one line, before any row starts
        table("--policy", "value_maps:demo.pt", "--primitives", "both")
    assert exited.value.code == 2
    assert "argument --policy: 'value_maps:demo.pt': checkpoint demo.pt not found" in capsys.readouterr().err


def test_a_task_file_written_again_is_the_same_run(tmp_path: Path) -> None:
    """Runs are keyed by the tasks in the file, not its bytes (an .npz stamps the time it
    was written): a task file generated again finds the rows finished with the first."""
    from funnels.robots.sim.tasks import load_tasks, save_tasks
    from funnels.skills import evaluate

    first = stand_in_tasks(tmp_path / "a.npz", 1)
    with np.load(first) as z:  # the same arrays, written another way: other bytes
        np.savez(tmp_path / "b.npz", **{k: z[k] for k in z.files})
    assert (tmp_path / "b.npz").read_bytes() != first.read_bytes()
    assert evaluate.task_digest(tmp_path / "b.npz") == evaluate.task_digest(first)
    moved = load_tasks(first)[0]
    moved.vertices = moved.vertices + 1e-9
    other = save_tasks([moved], tmp_path / "c.npz")
    assert evaluate.task_digest(other) != evaluate.task_digest(first)


class OffTablePolicy:
    """Proposes a pick&place far off the table: every one is refused before anything moves."""

    name = "off_table"
    last_info: dict = {}

    def act(self, obs, target, **_):
        return PickPlace(pick=(5.0, 5.0, 0.0), place=(5.1, 5.0, 0.0))


def test_a_funnel_episode_that_stops_early_says_why(tmp_path: Path, monkeypatch, capsys) -> None:
    from funnels.skills import evaluate
    from funnels.skills.policies import _POLICIES

    monkeypatch.setitem(_POLICIES, "off_table", f"{__name__}:OffTablePolicy")
    tasks = str(stand_in_tasks(tmp_path / "tasks.npz", 1))
    result = evaluate.run_funnel_episode(tasks, 0, policy="off_table", primitives="pick_place", steps=5)
    assert result.error == "" and len(result.history) == 1  # measured once, no action ran
    assert result.ended.startswith("canonicalize_align: the backend refused 3 actions in a row")
    # `funnels eval funnel` counts it and keeps the reason in episodes.csv (final and best rows).
    from funnels.behaviours import cli

    code = cli.main(["eval", "funnel", "--tasks", tasks, "--policy", "off_table", "--primitives", "pick_place",
                     "--steps", "5", "--workers", "0", "--out", str(tmp_path / "out")])
    assert code == 0
    assert "1 episodes (0 failed, 1 stopped before --steps 5" in capsys.readouterr().out
    rows = list(csv.DictReader((tmp_path / "out" / "episodes.csv").open()))
    assert [r["ended"] for r in rows] == [result.ended] * 2


def test_funnel_eval_images_are_what_keypoint_funnelled_reads(tmp_path: Path) -> None:
    """`funnels eval funnel --images` keeps each final view with the simulator's keypoints;
    bench/keypoint_funnelled.py reads them back (same view, same table points)."""
    import importlib.util

    import cv2

    from funnels.robots.base import Observation
    from funnels.robots.sim.camera import CameraConfig, make_camera
    from funnels.skills import evaluate

    camera = make_camera(CameraConfig(), 96)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (96, 96, 3), dtype=np.uint8)
    depth = rng.uniform(0.9, 1.0, (96, 96)).astype(np.float32)
    keypoints = {"left_sleeve": [0.1, 0.05, 0.01], "right_sleeve": [-0.1, 0.05, 0.01]}
    obs = Observation(rgb, depth, camera, 3.0, truth={"category": "shirt", "keypoints": keypoints})
    evaluate.save_final_view(tmp_path, 7, obs, {"iou": 0.7})

    spec = importlib.util.spec_from_file_location("keypoint_funnelled", ROOT / "bench" / "keypoint_funnelled.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    [(task, seen, truth, outcome, category)] = list(bench.views(tmp_path))
    assert task == 7 and outcome is None and category == "shirt"
    assert np.array_equal(seen.rgb, rgb) and np.array_equal(seen.depth, depth)
    assert {n: list(p) for n, p in truth.items()} == keypoints
    assert list(bench.views(tmp_path, min_iou=0.75)) == []  # a view short of a fold's start
    saved = json.loads((tmp_path / "007_final_keypoints.json").read_text())["pixels"]
    u, v = camera.table_to_pixel(np.array([keypoints["left_sleeve"]]))[0]
    assert np.allclose(saved["left_sleeve"], (u, v))
    found = {"template": {"left_sleeve": truth["left_sleeve"]}}
    bench.draw(tmp_path / "drawn.png", seen, truth, found)  # the template's dot on the true point
    drawn = cv2.cvtColor(cv2.imread(str(tmp_path / "drawn.png")), cv2.COLOR_BGR2RGB)
    assert tuple(drawn[int(round(v)), int(round(u))]) == (255, 220, 0)


def test_the_coverage_fling_stretches_the_garment_whatever_the_target() -> None:
    """The fold table's FlingBot-like row: the coverage-only policy grasps the visible pair
    farthest apart in the flat garment (a shirt: its sleeve ends), at least the grippers'
    clearance apart, left grasp to the left arm, and flings the same way for any target."""
    from funnels.robots.base import Observation
    from funnels.robots.sim.camera import CameraConfig, make_camera, render
    from funnels.robots.sim.garments import make_garment
    from funnels.skills.policies import make_policy

    shirt = make_garment("shirt", 3)
    pose = Pose2D(0.05, -0.03, 2.0)  # lying turned round on the table
    verts = pose.apply(shirt.vertices)
    camera = make_camera(CameraConfig(), 240)
    rgb, depth, mask = render(camera, verts, shirt.triangles, shirt.face_layer)
    obs = Observation(rgb, depth, camera, 0.0, truth={"vertices": verts, "goal_vertices": shirt.vertices,
                                                     "goal_pose": (0.0, 0.0, 0.0), "mask": mask})
    policy = make_policy("coverage_fling")
    fling = policy.act(obs, Pose2D(), primitives=("fling", "pick_place"))
    assert isinstance(fling, Fling) and fling.left[0] < fling.right[0]
    cuffs = verts[[shirt.keypoints["left_sleeve"], shirt.keypoints["right_sleeve"]], :2]
    grasps = np.array([fling.left[:2], fling.right[:2]])
    nearest = np.linalg.norm(grasps[:, None] - cuffs[None], axis=2).min(axis=1)
    assert nearest.max() < 0.06  # at the sleeve ends
    assert np.linalg.norm(grasps[0] - grasps[1]) >= policy.min_grasp_separation
    assert policy.act(obs, Pose2D(0.2, 0.1, 1.0), primitives=("fling",)) == fling  # blind to the target
    with pytest.raises(ValueError, match="only flings"):
        policy.act(obs, Pose2D(), primitives=("pick_place",))


class _LaidOutShirt(NullBackend):
    """A flat 60 x 50 cm stand-in garment, laid for each ironing stroke in turn as
    ``layouts`` says: (x offset, turned over?), 1 cm up (the sim's board is a mat flush
    with the table)."""

    def __init__(self, layouts: list[tuple[float, bool]]) -> None:
        super().__init__()
        self.layouts = layouts
        gx, gy = np.meshgrid(np.linspace(-0.3, 0.3, 31), np.linspace(-0.25, 0.25, 26))
        self.canonical = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]

    def ironing_board(self):
        return (0.0, 0.0), (0.3, 0.7), 0.0  # the sim's: 30 cm wide along y at the centre

    def observe(self):
        obs = super().observe()
        shift, turned_over = self.layouts[min(len(self.actions), len(self.layouts) - 1)]
        v = self.canonical.copy()
        if turned_over:  # the cloth's left half now lies at +x
            v[:, 0] = -v[:, 0]
        v[:, 0] += shift
        v[:, 2] = 0.01
        obs.truth = {"vertices": v, "goal_vertices": self.canonical, "goal_pose": (0.0, 0.0, 0.0)}
        return obs


@pytest.mark.parametrize("layouts, expected", [
    ([(0.15, False), (-0.15, False)], {"left": 1.0, "right": 1.0}),
    # The tree meant the left half first; the funnel laid the right one there: both count.
    ([(-0.15, False), (0.15, False)], {"left": 1.0, "right": 1.0}),
    # The best stroke is kept: the second put only part of the left half on the board.
    ([(0.15, False), (0.3, False)], {"left": 1.0, "right": 0.0}),
    # Turned over for the second stroke (the funnel's reward takes the mirror as canonical):
    # the cloth's left half lies on the board again, and the result says so.
    ([(0.15, False), (-0.15, True)], {"left": 1.0, "right": 0.0}),
])
def test_ironing_reports_which_halves_of_the_garment_were_on_the_board(tmp_path: Path, layouts, expected) -> None:
    path = tree(tmp_path, """
        name: t
        report: [ironed.left, ironed.right]
        root:
          sequence:
            name: both
            children:
              - iron_side: {side: left}
              - iron_side: {side: right}
    """)
    backend = _LaidOutShirt(layouts)
    result = runner.run(load_tree(path), backend, NullLog())
    assert result.status == "SUCCESS", result.reason
    assert {k: round(v, 2) for k, v in result.report.items()} == {f"ironed.{k}": v for k, v in expected.items()}
    # One stroke along the board's length (y; 30 x 70 cm at the centre), 8 cm inside its ends.
    assert [np.round(a.path, 6).tolist() for a in backend.actions] == [[[0.0, -0.27, 0.0], [0.0, 0.27, 0.0]]] * 2


def test_ironing_without_a_board_says_where_to_give_one(tmp_path: Path) -> None:
    path = tree(tmp_path, """
        name: t
        root: {iron_side: {side: left}}
    """)
    result = runner.run(load_tree(path), NullBackend(), NullLog())
    assert result.status == "FAILURE"
    assert "has no ironing board of its own: give iron_side a 'board'" in result.reason


def _slide_laid_out_shirt() -> dict:
    """A canonical shirt laid 15 cm right of centre, slid 30 cm left by the tree node (run
    in a fresh process, as the ironing stroke test is: see there)."""
    import tempfile

    from funnels.perception.reward import rewards
    from funnels.robots.sim.backend import SimBackend
    from funnels.robots.sim.tasks import make_task, place

    b = SimBackend(image_size=128)
    started: list = []
    start_motion = b.start
    b.start = lambda action: (started.append(action), start_motion(action))[1]
    try:
        b.reset(make_task("shirt", "canonical", 0, 0, world=b.world, vertex_budget=240))
        goal = b.task.goal_canonical
        b.restore_state(place(goal, (0.15, 0.0, 0.0)))
        b.bring_to_rest()
        before = b.world.vertices().copy()
        with tempfile.TemporaryDirectory() as folder:
            path = tree(Path(folder), """
                name: t
                root: {slide_garment: {offset: [-0.30, 0.0]}}
            """)
            result = runner.run(load_tree(path), b, NullLog())
        after = b.world.vertices()
        fit = rewards(after, place(goal, (-0.15, 0.0, 0.0)), canonical=goal)
        slid = before.copy()
        slid[:, 0] -= 0.30
        return dict(status=result.status, reason=result.reason, action=started[0],
                    moved=(after[:, :2].mean(0) - before[:, :2].mean(0)).tolist(),
                    off_rigid=float(np.linalg.norm(after[:, :2] - slid[:, :2], axis=1).mean()),
                    mirrored=bool(fit.mirrored), r_ca=float(fit.r_ca), centre_before=float(before[:, 0].mean()))
    finally:
        b.close()


def test_a_slid_garment_moves_whole_and_stays_the_right_way_up() -> None:
    """What iron_shirt.yaml relies on to lay the shirt's other half on the board: the slide
    takes the cloth across its centre, carries the body with it, and does not turn it over."""
    import multiprocessing

    from funnels.robots.base import DualPickPlace

    with multiprocessing.get_context("spawn").Pool(1) as pool:
        r = pool.apply(_slide_laid_out_shirt)
    assert r["status"] == "SUCCESS", r["reason"]
    a = r["action"]
    assert isinstance(a, DualPickPlace) and a.lift == pytest.approx(0.15)
    for pick, place in (a.left, a.right):  # each grasp carried by the offset, onto the table
        assert np.allclose(np.subtract(place[:2], pick[:2]), (-0.30, 0.0)) and place[2] == 0.0
    # Grasped across the slide (along y here), 2 x 13 cm apart, 10 cm ahead of the cloth's centre.
    assert abs(a.left[0][0] - a.right[0][0]) < 0.03
    assert (a.left[0][0] + a.right[0][0]) / 2 == pytest.approx(r["centre_before"] - 0.10, abs=0.02)
    assert abs(a.left[0][1] - a.right[0][1]) == pytest.approx(0.26, abs=0.03)
    dx, dy = r["moved"]
    assert -0.32 < dx < -0.26 and abs(dy) < 0.03, r["moved"]
    # Its shape kept: the mean vertex within 5 cm of the start slid rigidly (13 cm when grasped
    # on the centre line at a 6 cm lift, the trailing half folded over).
    assert r["off_rigid"] < 0.05
    assert not r["mirrored"] and r["r_ca"] < 0.08  # 0.19 folded over


@pytest.mark.parametrize("offset, message", [
    ("[0.0, 0.0]", "offset [0.0, 0.0] is no slide (under 1 mm)"),
    ("[-0.3, 0.0]", "no cloth in view"),
])
def test_a_slide_it_cannot_plan_fails_saying_why(tmp_path: Path, offset: str, message: str) -> None:
    path = tree(tmp_path, f"""
        name: t
        root: {{slide_garment: {{offset: {offset}}}}}
    """)
    result = runner.run(load_tree(path), NullBackend(), NullLog())
    assert result.status == "FAILURE" and message in result.reason, result.reason


class _ClothInView(NullBackend):
    """A 40 x 30 cm cloth seen at the table's centre (it stays there: a stand-in), and a dry
    run that refuses any grasp carried further than ``reach`` (m)."""

    def __init__(self, reach: float) -> None:
        super().__init__()
        self.image_size = 100  # 1 cm a pixel: the view is 1 x 1 m
        self.reach = reach
        self.checked = 0

    def observe(self):
        obs = super().observe()
        obs.rgb[35:65, 30:70] = (200, 80, 40)  # rows are -y, columns +x
        obs.truth = {"table_rgb": (0, 0, 0)}
        return obs

    def start(self, action):
        self.actions.append(action)
        reason = self.check(action)
        return DoneMotion(MotionStatus.FAILURE, reason) if reason else DoneMotion(MotionStatus.SUCCESS)

    def check(self, action):
        self.checked += 1
        far = max(np.linalg.norm(np.subtract(place[:2], pick[:2])) for pick, place in (action.left, action.right))
        return f"too far ({far:.2f} m)" if far > self.reach + 1e-9 else None


@pytest.mark.parametrize("reach, moves", [(0.5, [0.3]), (0.2, [0.15, 0.15])])
def test_a_slide_the_arms_cannot_make_at_once_is_made_in_parts(tmp_path: Path, reach: float, moves: list) -> None:
    path = tree(tmp_path, """
        name: t
        root: {slide_garment: {offset: [-0.30, 0.0]}}
    """)
    backend = _ClothInView(reach)
    result = runner.run(load_tree(path), backend, NullLog())
    assert result.status == "SUCCESS", result.reason
    carried = [round(float(np.linalg.norm(np.subtract(a.left[1][:2], a.left[0][:2]))), 4) for a in backend.actions]
    assert carried == moves
    first = backend.actions[0]
    # Across the slide (along y), 13 cm either side of the cloth's centre and 10 cm ahead of it.
    assert sorted(p[1] for p in (first.left[0], first.right[0])) == pytest.approx([-0.13, 0.13], abs=0.01)
    assert [p[0] for p in (first.left[0], first.right[0])] == pytest.approx([-0.1, -0.1], abs=0.01)


def test_a_slide_the_arms_cannot_make_even_in_parts_fails_with_the_backends_reason(tmp_path: Path) -> None:
    path = tree(tmp_path, """
        name: t
        root: {slide_garment: {offset: [-0.30, 0.0]}}
    """)
    backend = _ClothInView(0.1)
    result = runner.run(load_tree(path), backend, NullLog())
    assert result.status == "FAILURE"
    assert "slide_garment: DualPickPlace failed: too far (0.30 m)" in result.reason, result.reason
    assert backend.checked == 9  # every candidate dry-run, then the first offered and refused
