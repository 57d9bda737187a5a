"""Client sampling as pure functions (fedserver.sampling) and its configuration."""

from __future__ import annotations

import random
from collections import Counter
from pathlib import Path

import pytest

from fedserver.cli import build_parser, config_from_args, main
from fedserver.config import ServerConfig, build_config
from fedserver.sampling import (
    Cohort,
    Sampler,
    cohort_size,
    parse_sample,
    select,
    unavailable_reason,
)

ROBOTS = [f"robot-{i}" for i in range(5)]


# -- the draw ---------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 5, 13])
def test_select_returns_exactly_k_distinct_candidates(n: int) -> None:
    candidates = [f"r{i}" for i in range(n)]
    for k in range(n + 3):
        for round_number in range(1, 6):
            chosen = select(candidates, k, seed=7, round_number=round_number)
            assert len(chosen) == min(k, n)
            assert len(set(chosen)) == len(chosen) and set(chosen) <= set(candidates)


@pytest.mark.parametrize(
    ("sample", "available", "expected"),
    [
        (2, 5, 2),
        (2, 1, 1),  # fewer available than K: all of them
        (2, 0, 0),
        (0.3, 10, 3),  # ceil(0.3 * 10) is 3, although 0.3 * 10 == 3.0000000000000004
        (0.1, 10, 1),  # 0.1 as written, not the binary float just above it
        (0.25, 10, 3),
        (0.01, 5, 1),  # at least one while one is available
        (1.0, 7, 7),
        (0.5, 0, 0),
    ],
)
def test_cohort_size_counts_robots_or_rounds_a_fraction_up(
    sample: int | float, available: int, expected: int
) -> None:
    assert cohort_size(sample, available) == expected


def test_the_draw_is_a_function_of_seed_round_and_candidates() -> None:
    # Prepare
    shuffled = ROBOTS[:]
    random.Random(3).shuffle(shuffled)
    # Execute
    first = [select(ROBOTS, 2, seed=11, round_number=r) for r in range(1, 41)]
    again = [select(shuffled, 2, seed=11, round_number=r) for r in range(1, 41)]
    other_seed = [select(ROBOTS, 2, seed=12, round_number=r) for r in range(1, 41)]
    # Assert: same seed and round, same cohort (whatever the candidates' order); rounds and
    # seeds change it
    assert first == again
    assert len({tuple(sorted(c)) for c in first}) > 1
    assert first != other_seed


def test_a_robots_place_does_not_depend_on_the_other_candidates() -> None:
    # robot-9 joining does not reorder the others: whoever is picked without it and not
    # displaced by it is still picked (a restart seeing one robot more is predictable)
    for r in range(1, 30):
        without = select(ROBOTS, 2, seed=0, round_number=r)
        with_one_more = select([*ROBOTS, "robot-9"], 2, seed=0, round_number=r)
        assert set(with_one_more) - {"robot-9"} <= set(without)


def test_every_robot_is_picked_about_k_over_n_of_the_rounds() -> None:
    # 200 rounds, 2 of 5: each robot is picked ~Binomial(200, 0.4) times, mean 80 and standard
    # deviation 6.9; [50, 110] is +-4.3 sigma. The draw is deterministic (fixed seed), so this
    # cannot flake, and a biased draw (always the first ids, or a rank that ignores the round)
    # lands far outside it.
    counts = Counter(c for r in range(1, 201) for c in select(ROBOTS, 2, seed=2026, round_number=r))
    assert sum(counts.values()) == 400
    assert set(counts) == set(ROBOTS)
    assert all(50 <= counts[c] <= 110 for c in ROBOTS), counts
    # a larger fleet: 3 of 20, mean 30, sd 5.0
    fleet = [f"base-{i:02d}" for i in range(20)]
    counts = Counter(c for r in range(1, 201) for c in select(fleet, 3, seed=5, round_number=r))
    assert all(10 <= counts[c] <= 50 for c in fleet), counts


def test_no_seed_leaves_a_robot_out_for_long() -> None:
    # Whatever the seed, every robot of 5 is picked within 60 rounds of 2-of-5 draws
    # (P(never) = 0.6**60 ~ 5e-14 per robot and seed for a uniform draw)
    for seed in range(100):
        picked = {c for r in range(1, 61) for c in select(ROBOTS, 2, seed=seed, round_number=r)}
        assert picked == set(ROBOTS), seed


# -- availability -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("capabilities", "reason"),
    [
        ({}, None),
        ({"bridge": "sim", "learner": "ddqn"}, None),
        ({"available": "true"}, None),
        ({"available": "False"}, "available=false"),
        ({"available": "no"}, "available=false"),
        ({"docked": "true"}, "docked"),
        ({"docked": "0"}, None),
        ({"battery": "0.85"}, None),
        ({"battery": "0.2"}, None),  # at the minimum is enough
        ({"battery": "0.15"}, "battery 0.15 < min_battery 0.2"),
        ({"battery": "0.9", "docked": "yes"}, "docked"),
    ],
)
def test_availability_from_capabilities(capabilities: dict[str, str], reason: str | None) -> None:
    assert unavailable_reason(capabilities, min_battery=0.2) == reason


@pytest.mark.parametrize(
    ("capabilities", "message"),
    [
        ({"battery": "85%"}, "'battery' is the state of charge as a fraction in \\[0, 1\\]"),
        ({"battery": "85"}, "fraction in \\[0, 1\\]"),
        ({"battery": "nan"}, "fraction in \\[0, 1\\]"),
        ({"docked": "maybe"}, "'docked' must be true or false"),
        ({"available": ""}, "'available' must be true or false"),
    ],
)
def test_malformed_availability_is_an_error(capabilities: dict[str, str], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        unavailable_reason(capabilities, min_battery=0.2)


def test_unavailable_robots_are_never_sampled() -> None:
    # Prepare: robot-0 and robot-3 unavailable
    sampler = Sampler(sample=2, seed=1)
    available = {"robot-1", "robot-2", "robot-4"}
    # Execute
    cohorts = [sampler.open(r, available) for r in range(1, 201)]
    # Assert
    assert all(len(c.members) == 2 and c.members <= available for c in cohorts)
    assert set().union(*(c.members for c in cohorts)) == available


def test_with_fewer_available_than_k_the_round_takes_all_and_fills_up_later() -> None:
    sampler = Sampler(sample=3, seed=0)
    cohort = sampler.open(1, {"a"})
    assert cohort.members == {"a"} and sampler.short(cohort)
    # robots joining fill the places; once full, one more changes nothing
    grown = sampler.refill(cohort, {"a", "b", "c"}, reported=())
    assert grown is not None and grown.members == {"a", "b", "c"} and not sampler.short(grown)
    assert sampler.refill(grown, {"a", "b", "c", "d"}, reported=()) is None


def test_a_member_that_leaves_before_reporting_is_replaced_one_that_reported_stays() -> None:
    # Prepare
    sampler = Sampler(sample=2, seed=4)
    everyone = set(ROBOTS)
    cohort = sampler.open(3, everyone)
    first, second = sorted(cohort.members)
    # Execute: `first` reported, then both go away (left, or docked)
    refilled = sampler.refill(cohort, everyone - {first, second}, reported={first})
    # Assert: `first` keeps its place, `second`'s goes to an available robot
    assert refilled is not None and len(refilled.members) == 2
    assert first in refilled.members and second not in refilled.members
    # ...the next robot in the round's draw order
    order = select(everyone, 5, seed=4, round_number=3)
    assert refilled.members - {first} == {next(c for c in order if c not in (first, second))}


def test_a_stored_cohort_is_restored_only_for_its_round_and_options() -> None:
    sampler = Sampler(sample=2, seed=9)
    cohort = Cohort(4, frozenset({"a", "b"}))
    text = sampler.encode(cohort)
    assert sampler.decode(text, 4) == cohort
    assert sampler.decode(text, 5) is None
    assert Sampler(sample=2, seed=10).decode(text, 4) is None
    assert Sampler(sample=0.5, seed=9).decode(text, 4) is None
    assert Sampler(sample=1.0, seed=9).decode(Sampler(sample=1, seed=9).encode(cohort), 4) is None
    assert sampler.decode("not json", 4) is None and sampler.decode(None, 4) is None


# -- configuration ----------------------------------------------------------------------------
def test_sample_from_flags_and_file(tmp_path: Path) -> None:
    args = build_parser().parse_args(
        ["--sample", "3", "--sample-seed", "8", "--min-battery", "0.3"]
    )
    cfg = config_from_args(args)
    assert cfg.sample == 3 and isinstance(cfg.sample, int)
    assert cfg.sample_seed == 8 and cfg.min_battery == 0.3
    assert config_from_args(build_parser().parse_args(["--sample", "0.3"])).sample == 0.3
    assert config_from_args(build_parser().parse_args([])).sample is None  # default: everyone
    path = tmp_path / "server.toml"
    path.write_text("[server]\nsample = 0.25\nsample_seed = 4\n")
    assert build_config(path, {}).sample == 0.25
    assert build_config(path, {"sample": 2}).sample == 2  # the flag wins


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("abc", "sample must be a number of robots"),
        ("0", "sample must be at least 1 robot"),
        ("-2", "sample must be at least 1 robot"),
        ("1.5", "write 3, not 3.0"),
        ("0.0", "fraction in \\(0, 1\\]"),
        ("nan", "fraction in \\(0, 1\\]"),
    ],
)
def test_bad_sample_values_are_clear_errors(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_sample(text)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--sample", text])


def test_bad_sampling_settings_are_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="sample must be >= min_clients \\(3\\)"):
        ServerConfig(sample=2, min_clients=3)
    with pytest.raises(ValueError, match="sample must be an integer or a number"):
        ServerConfig(sample=True)  # (not taken for 1)
    with pytest.raises(ValueError, match="min_battery is a fraction in \\[0, 1\\]"):
        ServerConfig(sample=2, min_battery=20.0)
    with pytest.raises(ValueError, match="sample_seed must be in"):
        ServerConfig(sample=2, sample_seed=-1)
    path = tmp_path / "server.toml"
    path.write_text("[server]\nsample = 0\n")
    with pytest.raises(ValueError, match=r"server\.toml: \[server\]: sample must be at least 1"):
        build_config(path, {})


@pytest.mark.parametrize("strategy", ["fedasync", "fedbuff"])
def test_sampling_with_an_asynchronous_strategy_is_an_error(strategy: str) -> None:
    with pytest.raises(ValueError, match=f"strategy '{strategy}' is asynchronous.*synchronous"):
        build_config(None, {"strategy": strategy, "sample": 2})
    assert build_config(None, {"strategy": strategy}).sample is None  # fine without


@pytest.mark.parametrize("strategy", ["fedavg", "fedprox", "median", "krum"])
def test_sampling_works_with_synchronous_strategies(strategy: str) -> None:
    assert build_config(None, {"strategy": strategy, "sample": 5}).sample == 5


def test_a_cohort_too_small_for_the_robust_rule_is_an_error() -> None:
    # Krum with f = 1 needs 2f + 3 = 5 updates: 4 sampled robots could never be aggregated
    with pytest.raises(ValueError, match=r"sample = 4 robots per round is too few.*at least 5"):
        build_config(None, {"strategy": "krum", "sample": 4})
    assert build_config(None, {"strategy": "median", "sample": 1}).sample == 1


def test_fedserver_refuses_sampling_an_asynchronous_run_before_serving(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["--sample", "3", "--strategy", "fedbuff", "--state-dir", str(tmp_path / "s")])
    assert code == 2
    assert "client sampling (--sample) works with synchronous strategies only" in (
        capsys.readouterr().err
    )
    assert not (tmp_path / "s").exists()  # nothing was started
