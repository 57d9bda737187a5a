"""A short fedsim run end to end: processes, results directory, summary fields, figures."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
from tb_helpers import scalars

from fedclient.config import load_robot_config, parse_robot_config
from fedsim.cli import _run_parser, _run_spec, main
from fedsim.report import mean_ci, moving_average, wilson
from fedsim.specs import FleetSpec, robot_args, robot_toml

ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}


@pytest.mark.slow
def test_short_fedsim_run_writes_results_summary_and_figures(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "fedsim",
            "--agents",
            "2",
            "--episodes",
            "4",
            "--round-every",
            "2",
            "--eval-episodes",
            "3",
            "--max-episode-steps",
            "60",
            "--learner",
            "burn_in=64",
            "--layouts",
            "default,corridor",
            "--group",
            "two-robots",
            "--tensorboard",
            "tb",
            "--out",
            "run",  # relative, as in the README: resolved against the working directory
        ],
        env=ENV,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip().splitlines()[-1] == "run/report.md"
    summary = json.loads((out / "summary.json").read_text())
    (config,) = summary["configurations"].values()
    assert list(summary["groups"]) == ["two-robots"]
    assert config["agents"] == 2 and config["federated"] and config["strategy"] == "fedavg"
    assert config["eval_episodes"] == 6
    rates = sum(config["outcomes"][o]["rate"] for o in ("goal", "collision", "timeout"))
    assert abs(rates - 1.0) < 1e-9
    assert set(config["per_agent"]) == {"agent-1", "agent-2"}
    assert all(a["train_episodes"] == 4 for a in config["per_agent"].values())
    assert 0.0 <= config["normalised_reward_variance"] <= 0.25
    for fig in (
        "training_curves",
        "fig4_eval_rewards",
        "fig5_reward_distribution",
        "fig6_steps_vs_reward",
    ):
        data = (out / "figures" / f"{fig}.png").read_bytes()
        assert data.startswith(b"\x89PNG") and len(data) > 5000
    report = (out / "report.md").read_text()
    assert "Table 1" in report and "Wilson" in report
    # the server produced episodes / round_every = 2 versions and every process is gone
    server_log = (out / "server" / "server.log").read_text()
    assert "event=aggregated version=2" in server_log
    # fedsim provisioned its fleet: the operator's initial model, a token per robot
    assert "event=initial_model source=" in server_log and "init.npz" in server_log
    assert "auth=token" in server_log and "request_rejected" not in server_log
    tokens = sorted((out / "server" / "tokens").iterdir())
    assert [t.name for t in tokens] == ["agent-1.token", "agent-2.token"]
    assert all(t.stat().st_mode & 0o077 == 0 for t in tokens)
    configs = sorted(p.name for p in (out / "configs").iterdir())
    assert configs == ["agent-1.toml", "agent-2.toml"]
    assert 'layout = "corridor"' in (out / "configs" / "agent-2.toml").read_text()
    # one TensorBoard log dir for the fleet: each robot's run and the server's side by side
    runs = {p.name: scalars(p) for p in (tmp_path / "tb").iterdir()}
    assert set(runs) == {"agent-1", "agent-2", "server"}
    assert [s for s, _ in runs["server"]["round/participants"]] == [1, 2]
    assert len(runs["agent-2"]["train/return"]) == 4 and "eval/success_rate" in runs["agent-1"]
    # the fleet's progress, off a terminal: plain lines per robot and phase (fedsim polls the
    # robots' progress files, so on a loaded machine it may miss a short round, never the end)
    assert "] train round " in result.stderr
    assert "[agent-1] eval 3/3" in result.stderr and "[agent-2] eval 3/3" in result.stderr
    assert "[.] agent-2 finished" in result.stderr


def test_robot_files_give_each_agent_its_world_and_behaviour(tmp_path: Path) -> None:
    spec = FleetSpec(
        name="x",
        agents=3,
        episodes=4,
        round_every=2,
        layouts=("a", "b"),
        delays=(0.0, 0.5),
        speeds=(1.0, 0.5),
        malicious=1,
        attack="scale",
        task={"turn_speed": 1.0},
    )
    texts = [robot_toml(spec, i, tmp_path, 1234) for i in range(3)]
    tasks = [tomllib.loads(t)["task"] for t in texts]
    assert tasks[0] == tasks[2] == {"turn_speed": 1.0}  # full speed: the fleet's settings
    assert tasks[1] == {"turn_speed": 0.5, "forward_speed": 0.25}  # half the default 0.5 m/s
    assert ['layout = "a"' in t for t in texts] == [True, False, True]
    assert all('address = "127.0.0.1:1234"' in t for t in texts)
    # the experiment is in the robot entry point's options, the robot files are plain ones
    assert [robot_args(spec, i) for i in range(3)] == [
        [],
        ["--episode-delay", "0.5"],
        ["--attack", "scale", "--attack-scale", "10.0"],
    ]
    for i, text in enumerate(texts):
        path = tmp_path / f"robot-{i}.toml"
        path.write_text(text)
        cfg = load_robot_config(path)  # what a production robot's file may hold
        assert cfg.robot.id == f"agent-{i + 1}" and cfg.train.max_episode_steps is None


@pytest.mark.parametrize(
    ("flags", "goal", "gamma"),
    [([], 10.0, 0.95), (["--paper-reward"], 1.0, 0.9)],
)
def test_the_paper_reward_flag_gives_the_papers_goal_not_the_default(
    tmp_path: Path, flags: list[str], goal: float, gamma: float
) -> None:
    # The task's default goal is fedsim's tuned +10: --paper-reward must set +1 itself
    args = _run_parser().parse_args(["--out", str(tmp_path), *flags])
    spec = _run_spec(args)
    cfg = parse_robot_config(tomllib.loads(robot_toml(spec, 0, tmp_path, 1234)))
    assert (cfg.task.goal_reward, cfg.learner.gamma) == (goal, gamma)


def test_fleet_spec_validation() -> None:
    with pytest.raises(ValueError, match=r"--speeds must all be > 0"):
        FleetSpec(name="x", speeds=(1.0, 0.0))
    with pytest.raises(ValueError, match=r"--delays must all be >= 0"):
        FleetSpec(name="x", delays=(-1.0,))
    with pytest.raises(ValueError, match="multiple of --round-every"):
        FleetSpec(name="x", episodes=10, round_every=3)
    with pytest.raises(ValueError, match=r"--malicious must be in 0\.\.2"):
        FleetSpec(name="x", agents=2, malicious=3)
    with pytest.raises(ValueError, match=r"--attack must be one of sign_flip, scale"):
        FleetSpec(name="x", attack="none")
    with pytest.raises(ValueError, match=r"--max-episode-steps must be >= 1"):
        FleetSpec(name="x", max_episode_steps=0)
    with pytest.raises(ValueError, match=r"--sample \(4\) must not exceed --agents \(3\)"):
        FleetSpec(name="x", agents=3, sample=4)
    with pytest.raises(ValueError, match="--sample needs a federated run"):
        FleetSpec(name="x", sample=2, federated=False)
    with pytest.raises(ValueError, match="fraction in"):
        FleetSpec(name="x", sample=1.5)


def test_a_misspelled_task_key_is_refused_before_anything_starts(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"^--task: unknown option 'goal_rewrd'; known"):
        FleetSpec(name="x", task={"goal_rewrd": 3})


@pytest.mark.parametrize(
    ("flag", "value", "shown"),
    [
        ("--task", "goal_rewrd=3", "--task: unknown option 'goal_rewrd'"),
        ("--learner", "gama=0.9", "--learner: unknown option 'gama'"),
        ("--bridge", "layuot=x", "--bridge: bridge 'sim': unknown option 'layuot'"),
    ],
)
def test_a_misspelled_option_is_a_usage_error_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flag: str, value: str, shown: str
) -> None:
    # Execute: a federated run whose robots' options have a typo (the learner's and the
    # bridge's are found by fedclient init-model, the task's before it)
    out = tmp_path / "run"
    argv = ["--agents", "2", "--episodes", "2", "--round-every", "1", "--eval-episodes", "1",
            "--out", str(out), flag, value]  # fmt: skip
    code = main(argv)
    # Assert: a usage error naming the option, no traceback, no server started
    err = capsys.readouterr().err
    assert code == 2, err
    line = next(line for line in err.splitlines() if line.startswith("fedsim: error: "))
    assert shown in line and "Traceback" not in err
    assert not (out / "server" / "state").exists()


@pytest.mark.parametrize(
    ("argv", "usage", "mentions"),
    [
        (["--help"], "usage: fedsim [-h]", ("fedsim paper --help", "fedsim report --help")),
        (["paper", "--help"], "usage: fedsim paper [-h]", ("--seeds",)),
        (["report", "--help"], "usage: fedsim report [-h]", ("RESULTS_DIR",)),
    ],
)
def test_every_mode_has_its_help(
    capsys: pytest.CaptureFixture[str], argv: list[str], usage: str, mentions: tuple[str, ...]
) -> None:
    with pytest.raises(SystemExit) as done:
        main(argv)
    out = capsys.readouterr().out
    assert done.value.code == 0 and out.startswith(usage)
    assert all(text in out for text in mentions)


def test_the_standin_help_lists_every_accepted_option(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from fedsim.specs import STANDIN_OPTIONS

    with pytest.raises(SystemExit):
        main(["--help"])
    out = " ".join(capsys.readouterr().out.split())  # (unwrapped)
    assert f"({', '.join(STANDIN_OPTIONS)}; repeatable)" in out


def test_the_report_mode_takes_one_results_directory(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["report", str(tmp_path)]) == 2  # (no fedsim.json: refused, as before)
    assert "fedsim: error: " in capsys.readouterr().err
    with pytest.raises(SystemExit) as done:
        main(["report"])
    assert done.value.code == 2 and "RESULTS_DIR" in capsys.readouterr().err


def test_a_sampled_fleet_closes_rounds_on_its_cohort() -> None:
    from fedsim.launch import server_args

    # Prepare / Execute: 5 agents, 2 of them per round, and 40% of them
    by_count = server_args(FleetSpec(name="x", agents=5, sample=2, seed=7), Path("st"))
    by_share = server_args(FleetSpec(name="x", agents=5, sample=0.4), Path("st"))
    everyone = server_args(FleetSpec(name="x", agents=5), Path("st"))
    # Assert: the server samples with the fleet's seed and a round closes on the cohort
    flag = {k: v for k, v in itertools.pairwise(by_count) if k.startswith("--")}
    assert flag["--sample"] == "2" and flag["--sample-seed"] == "7"
    assert flag["--min-clients"] == "2"
    assert by_share[by_share.index("--min-clients") + 1] == "2"
    assert "--sample" not in everyone and everyone[everyone.index("--min-clients") + 1] == "5"


@pytest.mark.slow
def test_a_sampled_fedsim_run_trains_k_robots_per_round(tmp_path: Path) -> None:
    # Prepare / Execute: 3 robots, 2 per round, 2 rounds of 2 episodes
    result = subprocess.run(
        [sys.executable, "-m", "fedsim", "--agents", "3", "--sample", "2", "--episodes", "4",
         "--round-every", "2", "--eval-episodes", "2", "--max-episode-steps", "40",
         "--learner", "burn_in=64", "--out", str(tmp_path / "run")],
        env=ENV, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    # Assert: each round aggregated exactly 2 updates; robots left out trained nothing then
    assert result.returncode == 0, result.stderr[-3000:]
    log = (tmp_path / "run" / "server" / "server.log").read_text()
    aggregated = [line for line in log.splitlines() if "event=aggregated" in line]
    assert len(aggregated) == 2 and all(" updates=2 " in line for line in aggregated), aggregated
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    (config,) = summary["configurations"].values()
    episodes = sorted(a["train_episodes"] for a in config["per_agent"].values())
    assert sum(episodes) == 2 * 2 * 2 and all(e in (0, 2, 4) for e in episodes), episodes


def test_wilson_interval_and_moving_average() -> None:
    lo, hi = wilson(90, 100)
    assert 0.82 < lo < 0.83 and 0.94 < hi < 0.95  # textbook values 0.8256, 0.9448
    assert wilson(0, 0) == (0.0, 0.0)
    assert moving_average([1, 2, 3, 4], window=2).tolist() == [1.0, 1.5, 2.5, 3.5]


@pytest.mark.parametrize("plain_run", [False, True], ids=["fedsim-paper", "fedsim-run-group"])
def test_report_pools_seeds_and_gives_an_interval_over_them(
    tmp_path: Path, plain_run: bool
) -> None:
    # Prepare: two seeds of one configuration, written as `fedsim paper --seeds 2` would, or
    # as two `fedsim --group 3-agents-fedavg --seed S --out seed-S/3-agents-fedavg` runs
    from fedsim.report import write_report

    for seed, goals in ((0, 3), (1, 1)):
        run = tmp_path / f"seed-{seed}" / "3-agents-fedavg"
        agent = run / "agents" / "agent-1"
        agent.mkdir(parents=True)
        (run / "fedsim.json").write_text(
            json.dumps(
                {
                    "name": "." if plain_run else f"seed-{seed}/3-agents-fedavg",
                    "group": "3-agents-fedavg",
                    "federated": True,
                    "strategy": "fedavg",
                }
            )
        )
        rows = [
            {
                "reward": 10.0 if i < goals else -1.0,
                "steps": 10,
                "outcome": "goal" if i < goals else "collision",
            }
            for i in range(4)
        ]
        (agent / "eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        (agent / "train.jsonl").write_text(json.dumps({"return": 1.0}) + "\n")
        (agent / "eval-maze").mkdir()  # an evaluation on a layout the agent did not train on
        (agent / "eval-maze" / "eval.jsonl").write_text(
            "".join(json.dumps(r) + "\n" for r in rows[:2])
        )
        (run / "wall_time.json").write_text(json.dumps({"seconds": 100.0 + 40 * seed}))
    # Execute
    summary = write_report(tmp_path)
    # Assert: success 3/4 and 1/4 -> mean 0.5, t(1) interval 0.5 +- 12.706 * 0.3536 / sqrt(2)
    assert sorted(summary["configurations"]) == [
        "seed-0/3-agents-fedavg",
        "seed-1/3-agents-fedavg",
    ]
    group = summary["groups"]["3-agents-fedavg"]
    over = group["success_over_seeds"]
    assert group["seeds"] == 2 and group["eval_episodes"] == 8
    assert over["per_seed"] == [0.75, 0.25] and over["mean"] == 0.5
    assert over["ci95_low"] == 0.0 and over["ci95_high"] == 1.0  # 0.5 -+ 3.18, clipped
    # maze: seed 0 has 2 goals of 2, seed 1 has 1 of 2 -> 3 of 4 pooled
    maze = group["extra_evals"]["maze"]
    assert maze["episodes"] == 4 and maze["outcomes"]["goal"]["rate"] == 0.75
    assert group["wall_seconds"] == {"mean": 120.0, "per_seed": [100.0, 140.0]}
    report = (tmp_path / "report.md").read_text()
    assert "| 3-agents-fedavg | 2 | 120.0 s | 100 s, 140 s |" in report
    assert "| configuration | seeds | mean wall time | per seed |\n|---|---|---|---|\n" in report
    six = "|---|---|---|---|---|---|"
    assert f"| timeout |\n{six}\n| seed-0/3-agents-fedavg | agent-1 | maze |" in report
    assert group["outcomes"]["goal"]["rate"] == 0.5
    assert "(n=2: 75.0%, 25.0%)" in (tmp_path / "report.md").read_text()


def test_interval_over_seeds_uses_student_t() -> None:
    # three seeds: mean 0.85, sd 0.05, half-width t(2) * 0.05 / sqrt(3) = 4.303 * 0.02887
    ci = mean_ci([0.9, 0.8, 0.85])
    assert abs(ci["mean"] - 0.85) < 1e-12
    assert abs(ci["ci95_low"] - (0.85 - 4.303 * 0.05 / 3**0.5)) < 1e-9
    assert abs(ci["ci95_high"] - (0.85 + 4.303 * 0.05 / 3**0.5)) < 1e-9
    assert mean_ci([0.7])["ci95_low"] == 0.7  # one run: no interval


def _children(pid: int) -> set[int]:
    """PIDs whose parent is ``pid`` (from /proc)."""
    found = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.add(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
def test_ctrl_c_stops_every_process_fedsim_started(tmp_path: Path) -> None:
    # Prepare: a fedsim run long enough to interrupt mid-training
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "fedsim",
            "--agents",
            "2",
            "--episodes",
            "400",
            "--round-every",
            "200",
            "--out",
            str(tmp_path / "run"),
        ],
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        children: set[int] = set()
        for _ in range(600):  # until the server and both robots run (bounded: 60 s)
            children |= _children(proc.pid)
            if len(children) >= 3 and (tmp_path / "run" / "configs" / "agent-2.toml").exists():
                break
            time.sleep(0.1)
        assert len(children) >= 3
        time.sleep(1.0)
        # Execute: Ctrl-C (SIGINT) to fedsim alone
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    # Assert: fedsim says so and exits 130; none of its children is left running
    assert code == 130
    assert proc.stderr is not None and "interrupted" in proc.stderr.read().decode()
    assert [pid for pid in children if _alive(pid)] == []


def test_report_refuses_a_run_without_evaluation_logs(tmp_path: Path) -> None:
    from fedsim.report import write_report

    (tmp_path / "fedsim.json").write_text(json.dumps({"name": ".", "federated": True}))
    with pytest.raises(ValueError, match="no evaluation logs"):
        write_report(tmp_path)
    assert not (tmp_path / "report.md").exists()
