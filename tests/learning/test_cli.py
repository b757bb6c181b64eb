"""``wormlearn``: JSON output, the commands end to end, and one-line errors with status 2."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import types
from pathlib import Path

import matplotlib.image
import pytest

from learning import cli
from learning.cli import main, parse_size
from learning.qlearning import train_q
from learning.store import load

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
QUICK_TRAIN = [
    "train",
    "--segments",
    "3",
    "--algorithm",
    "q-learning",
    "--trials",
    "300",
    "--steps",
    "30",
    "--seed",
    "2",
]


def run_json(capsys, argv):
    """Run ``main(argv + --json)``: status 0 and exactly one JSON object on one line."""
    status = main([*argv, "--json"])
    out, err = capsys.readouterr()
    assert status == 0, err
    lines = out.splitlines()
    assert len(lines) == 1, out
    payload = json.loads(lines[0])
    assert isinstance(payload, dict)
    return payload


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory) -> Path:
    path: Path = tmp_path_factory.mktemp("policies") / "q3.npz"
    assert main([*QUICK_TRAIN, "--out", str(path), "--json"]) == 0
    return path


def test_train_json(capsys, tmp_path):
    out = tmp_path / "p.npz"
    payload = run_json(capsys, [*QUICK_TRAIN, "--out", str(out)])
    assert payload["command"] == "train"
    assert payload["algorithm"] == "q-learning"
    assert payload["config"]["alpha"] == 0.7 and payload["config"]["gamma"] == 0.4  # the paper's
    assert payload["config"]["trials"] == 300
    assert payload["working"] == [0, 1, 2]
    assert len(payload["greedy_gait_deg"]) == len(payload["greedy_cycle"]) > 0
    assert all(len(row) == 3 for row in payload["greedy_gait_deg"])
    assert payload["table_bytes"] == 216 * 216 * 8
    assert payload["out"] == str(out)
    stored = load(out)
    assert stored.greedy_cycle == payload["greedy_cycle"]
    assert stored.trial_rewards.shape == (300,)


def test_train_text_shows_the_gait_speed_and_time(capsys):
    assert main([*QUICK_TRAIN, "--parallel", "8", "--alpha", "0.5", "--gamma", "0.3"]) == 0
    out, err = capsys.readouterr()
    assert "greedy gait" in out and "mm/step" in out and "mm/s" in out and " s\n" in out
    assert "seg0" in out and "seg2" in out
    assert err == ""  # no progress bar when stderr is not a terminal


def test_train_with_a_failed_segment(capsys):
    payload = run_json(
        capsys,
        [
            "train",
            "--segments",
            "4",
            "--working",
            "0,1,3",
            "--algorithm",
            "q-learning",
            "--trials",
            "20",
            "--steps",
            "10",
        ],
    )
    assert payload["working"] == [0, 1, 3]
    assert all(row[2] == 0.0 for row in payload["greedy_gait_deg"])  # failed: at rest


def test_train_refuses_six_segments_of_q_learning(capsys):
    status = main(["train", "--algorithm", "q-learning"])
    out, err = capsys.readouterr()
    assert status == 2 and out == ""
    assert err.count("\n") == 1
    assert err.startswith("wormlearn: ") and "17.4 GB" in err


def test_train_memory_budget_applies(capsys):
    status = main([*QUICK_TRAIN, "--memory-budget", "100kB"])
    _out, err = capsys.readouterr()
    assert status == 2 and "373,248 bytes" in err and "100,000 bytes" in err


def test_train_defaults_to_the_factored_actor_critic_in_lockstep(capsys):
    payload = run_json(capsys, ["train", "--segments", "3", "--trials", "30", "--steps", "10"])
    assert payload["algorithm"] == "actor-critic-factored"
    assert payload["config"]["alpha"] == 0.6 and payload["config"]["gamma"] == 0.9
    assert payload["config"]["parallel_episodes"] == 8


def test_train_parallel_defaults(capsys):
    q = run_json(capsys, QUICK_TRAIN)
    assert q["config"]["parallel_episodes"] == 1  # the paper's sequential trials
    chosen = run_json(
        capsys, ["train", "--segments", "3", "--trials", "8", "--steps", "5", "--parallel", "2"]
    )
    assert chosen["config"]["parallel_episodes"] == 2


def test_train_dispatches_other_learners_to_learning_train(capsys, monkeypatch):
    calls = []

    def fake_train(mdp, config, progress=None):
        calls.append((mdp.k, config.algorithm, config.alpha))
        return train_q(mdp, dataclasses.replace(config, algorithm="q-learning"), progress)

    fake = types.ModuleType("learning.learners")
    fake.train = fake_train  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "learning.learners", fake)
    payload = run_json(
        capsys,
        [
            "train",
            "--segments",
            "3",
            "--algorithm",
            "actor-critic-factored",
            "--trials",
            "20",
            "--steps",
            "10",
        ],
    )
    assert calls == [(3, "actor-critic-factored", 0.6)]
    assert payload["algorithm"] == "actor-critic-factored"


def test_progress_bar_on_a_terminal_only(capsys, monkeypatch):
    with cli.progress_bar(10, "x") as progress:
        assert progress is None  # captured stderr is not a terminal
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    with cli.progress_bar(10, "q-learning") as progress:
        assert progress is not None
        progress(4)
        progress(10)
    _out, err = capsys.readouterr()
    assert "q-learning" in err and "10/10" in err


def test_eval_json(capsys, policy_file):
    payload = run_json(capsys, ["eval", str(policy_file)])
    assert payload["command"] == "eval"
    assert payload["kind"] == "policy" and payload["algorithm"] == "q-learning"
    assert payload["greedy_cycle"] == load(policy_file).greedy_cycle
    assert payload["segments"] == 3
    again = run_json(capsys, ["eval", str(policy_file), "--segments", "3", "--working", "0,1,2"])
    assert again["mm_per_step"] == payload["mm_per_step"]


def test_eval_refuses_another_robot(capsys, policy_file):
    assert main(["eval", str(policy_file), "--segments", "4"]) == 2
    _out, err = capsys.readouterr()
    assert err.count("\n") == 1
    assert "n_segments is 3 in the file but 4 here" in err


def test_optimum_json(capsys):
    payload = run_json(capsys, ["optimum", "--segments", "3"])
    assert payload["command"] == "optimum"
    assert payload["method"] == "howard"
    assert payload["mm_per_step"] > 10.0
    karp = run_json(capsys, ["optimum", "--segments", "3", "--method", "karp"])
    assert karp["mm_per_step"] == pytest.approx(payload["mm_per_step"], abs=1e-9)
    per_s = run_json(capsys, ["optimum", "--segments", "3", "--objective", "mm_per_s"])
    assert per_s["mm_per_s"] > payload["mm_per_s"]
    assert main(["optimum", "--segments", "3"]) == 0
    assert "best cycle in mm/step" in capsys.readouterr().out


def test_compare_json(capsys, policy_file):
    payload = run_json(capsys, ["compare", "--segments", "3", "--policy", str(policy_file)])
    names = [row["name"] for row in payload["rows"]]
    assert names == [
        "optimum (mm/step)",
        "optimum (mm/s)",
        "two-motion",
        "regressive-wave",
        str(policy_file),
    ]
    rows = {row["name"]: row for row in payload["rows"]}
    assert rows["optimum (mm/step)"]["fraction_of_optimum_mm_per_step"] == pytest.approx(1.0)
    assert rows["optimum (mm/s)"]["fraction_of_optimum_mm_per_s"] == pytest.approx(1.0)
    for row in payload["rows"]:
        assert row["fraction_of_optimum_mm_per_step"] <= 1.0 + 1e-9
        assert row["fraction_of_optimum_mm_per_s"] <= 1.0 + 1e-9
    assert 0.9 < rows["two-motion"]["fraction_of_optimum_mm_per_step"] < 1.0


def test_compare_six_segments_has_no_optimum(capsys):
    payload = run_json(capsys, ["compare"])
    assert payload["optimum_available"] is False
    rows = {row["name"]: row for row in payload["rows"]}
    assert rows["two-motion"]["mm_per_step"] == pytest.approx(39.4, abs=0.2)
    assert rows["two-motion"]["fraction_of_optimum_mm_per_step"] is None
    assert main(["compare"]) == 0
    assert "no exact optimum" in capsys.readouterr().out


def test_plot_draws_the_learning_curve_and_the_angles(capsys, policy_file, tmp_path, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")  # no display, whatever the machine has
    payload = run_json(capsys, ["plot", str(policy_file), "--out-dir", str(tmp_path / "figs")])
    files = [Path(f) for f in payload["files"]]
    assert [f.name for f in files] == ["q3-rewards.png", "q3-angles.png"]
    assert sorted((tmp_path / "figs").iterdir()) == sorted(files)
    for f in files:
        assert f.read_bytes()[:8] == PNG_MAGIC
        assert f.stat().st_size > 5000
        # A whole picture that decodes, at the size drawn (8 x 4.5 in at 120 dpi), not blank.
        pixels = matplotlib.image.imread(f)
        assert pixels.shape[:2] == (540, 960), f.name
        assert pixels[..., :3].min() < 0.5 < pixels[..., :3].max(), f.name


def test_plot_without_matplotlib_says_how_to_install_it(capsys, policy_file, tmp_path, monkeypatch):
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    assert main(["plot", str(policy_file), "--out-dir", str(tmp_path)]) == 2
    _out, err = capsys.readouterr()
    assert err == "wormlearn: matplotlib is not installed: pip install 'wormd[plot]'\n"
    assert list(tmp_path.glob("*.png")) == []


def test_ctrl_c_exits_130_quietly(capsys, monkeypatch):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setitem(cli._COMMANDS, "optimum", interrupted)
    assert main(["optimum", "--segments", "3"]) == 130
    assert capsys.readouterr() == ("", "")


def test_parse_size():
    assert parse_size("1073741824") == 1 << 30
    assert parse_size("1GiB") == parse_size("1G") == parse_size("1gib") == 1 << 30
    assert parse_size("17.4GB") == 17_400_000_000
    assert parse_size("500MB") == 500_000_000
    assert parse_size("512MiB") == 512 << 20
    assert parse_size("100kB") == 100_000
    for bad in ("", "lots", "1iB", "-5", "1PB"):
        with pytest.raises(ValueError, match="expected a size"):
            parse_size(bad)


BAD_ARGUMENTS = {
    "two working segments": ["train", "--working", "0,1"],
    "unknown algorithm": ["train", "--algorithm", "sarsa"],
    "negative trials": ["train", "--trials", "-5"],
    "zero steps": ["train", "--steps", "0"],
    "working index out of range": ["train", "--working", "0,1,6"],
    "repeated working index": ["optimum", "--working", "0,1,1,2"],
    "malformed working list": ["optimum", "--working", "0;1;2"],
    "alpha out of range": [
        "train",
        "--segments",
        "3",
        "--algorithm",
        "q-learning",
        "--alpha",
        "1.5",
    ],
    "bad memory budget": ["train", "--memory-budget", "plenty"],
    "missing file": ["eval", "/nonexistent/policy.npz"],
    "missing policy in compare": ["compare", "--segments", "3", "--policy", "/nonexistent.npz"],
    "optimum over six segments": ["optimum"],
    "no command": [],
    "unknown command": ["dance"],
    "unknown option": ["optimum", "--fast"],
    "output directory missing": [
        "train",
        "--segments",
        "3",
        "--algorithm",
        "q-learning",
        "--out",
        "/nonexistent/dir/p.npz",
    ],
}


@pytest.mark.parametrize("argv", BAD_ARGUMENTS.values(), ids=BAD_ARGUMENTS.keys())
def test_bad_arguments_exit_2_with_one_line(argv):
    proc = subprocess.run(
        [sys.executable, "-m", "learning.cli", *argv],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert proc.stderr.count("\n") == 1, proc.stderr
    assert proc.stderr.startswith("wormlearn")
    assert "Traceback" not in proc.stderr


def test_messages_say_what_is_wrong():
    def stderr_of(argv):
        return subprocess.run(
            [sys.executable, "-m", "learning.cli", *argv],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        ).stderr

    assert "peristalsis needs at least 3" in stderr_of(["train", "--working", "0,1"])
    assert "out of range" in stderr_of(["train", "--working", "0,1,6"])
    assert "does not exist" in stderr_of(["eval", "/nonexistent/policy.npz"])
    assert "at most 4 working segments" in stderr_of(["optimum"])
