"""Client sampling: which registered robots train in a synchronous round (``fedserver --sample``).

With ``sample`` set, each synchronous round trains a *cohort* of the registered robots instead
of all of them: ``sample = K`` (an integer >= 1) picks K robots, ``sample = F`` (a fraction in
(0, 1]) picks ``ceil(F * n)`` of the n available ones. A robot outside the cohort is not dropped:
its status says ``not_selected`` and it waits for the next version, whose round may pick it.

Availability comes from the capabilities a robot reports at Join (it joins again to change
them, e.g. when it docks). Only these keys are read, and only when sampling is on:

* ``available``: ``"false"`` (or ``"no"``, ``"0"``) takes the robot out of sampling;
* ``docked``: ``"true"`` (or ``"yes"``, ``"1"``) does the same (a robot on its charger);
* ``battery``: the state of charge as a fraction in [0, 1] (``"0.15"``); below the server's
  ``min_battery`` the robot is not sampled.

A missing key means "available". A value that is none of these is refused at Join (the robot's
operator is told which key and why). Unavailable robots are never sampled; when fewer robots
are available than the round wants, the round takes all of them (logged).

A cohort is never smaller than the round needs to close (``minimum``: the server's
``min_clients``, or more when the strategy's rule needs more updates, Krum's 2f + 3): a
fraction that would give fewer takes that many, while that many are available.

Selection is uniform without replacement, and a pure function of ``(seed, round, robot id)``:
every candidate gets the key ``BLAKE2b(seed, round, id)`` and the cohort is the candidates with
the smallest keys. A key does not depend on who else is a candidate, so a restart that sees the
same candidates picks the same cohort, and filling a place left empty (below) takes the next
robot in the same order. Keyed hashes, unlike ``random`` or numpy generators, give the same
answer on every Python and numpy version; the server also stores each round's cohort with the
version that opens it (``StateStore`` meta), so a restart never re-draws a round that was open.

A round's cohort changes only while it is open, in two ways: a member that has not reported yet
and leaves, expires or becomes unavailable is removed (its place goes to the next available
robot in key order), and places the round wants but could not fill (too few robots available
when it opened or, with a fraction, more robots available since) are filled as robots join or
become available, in the order they do (so a round that opens before its robots connect is
filled first come, first served). A member that reported keeps its place; nobody is removed
to shrink a cohort. The coordinator also *grows* a round's cohort (:meth:`Sampler.grow`) when
its deadline passes with fewer updates than it needs: members that are alive but never report
(a robot that refused the model, or is stuck) then cannot hold the round for good. This
module is pure (no I/O); ``fedserver.coordinator`` persists and logs.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Collection, Iterable, Set
from dataclasses import dataclass
from fractions import Fraction

# (the keys and the rule the module text names, shared with the robot side)
from fedrl.availability import AVAILABLE_KEY as AVAILABLE_KEY
from fedrl.availability import BATTERY_KEY as BATTERY_KEY
from fedrl.availability import DOCKED_KEY as DOCKED_KEY
from fedrl.availability import unavailable_reason as unavailable_reason

SampleSpec = int | float
"""A number of robots (``int`` >= 1) or a fraction of the available ones (``float`` in (0, 1])."""


def check_sample(sample: object) -> None:
    """Raise ``ValueError`` unless ``sample`` is a valid :data:`SampleSpec`."""
    if isinstance(sample, bool) or not isinstance(sample, int | float):
        raise ValueError(
            f"sample must be a number of robots (an integer >= 1) or a fraction in (0, 1], "
            f"got {sample!r}"
        )
    if isinstance(sample, int):
        if sample < 1:
            raise ValueError(f"sample must be at least 1 robot, got {sample}")
    elif not (math.isfinite(sample) and 0 < sample <= 1):
        raise ValueError(
            f"sample must be a fraction in (0, 1] of the available robots or an integer "
            f"number of robots (write 3, not 3.0), got {sample!r}"
        )


def parse_sample(text: str) -> SampleSpec:
    """``"3"`` -> 3 robots, ``"0.3"`` -> 30 %: what ``--sample`` reads (checked)."""
    value: SampleSpec
    try:
        value = int(text)
    except ValueError:
        try:
            value = float(text)
        except ValueError:
            raise ValueError(
                f"sample must be a number of robots (e.g. 5) or a fraction (e.g. 0.3), got {text!r}"
            ) from None
    check_sample(value)
    return value


def cohort_size(sample: SampleSpec, available: int) -> int:
    """Robots a round trains with ``available`` robots available: ``min(K, available)``, or
    ``ceil(F * available)`` (at least 1 while one is available). The fraction is read as the
    decimal it was written as (0.1 is 1/10, not the binary float just above it), so 0.3 of 10
    robots is 3, not 4."""
    if available <= 0:
        return 0
    if isinstance(sample, int):
        return min(sample, available)
    wanted = math.ceil(Fraction(repr(sample)) * available)
    return max(1, min(wanted, available))


def selection_key(seed: int, round_number: int, client_id: str) -> bytes:
    """The robot's place in round ``round_number``'s draw (smaller is picked first)."""
    text = f"fedrl-sample\x00{seed}\x00{round_number}\x00{client_id}"
    return hashlib.blake2b(text.encode(), digest_size=16).digest()


def select(candidates: Iterable[str], size: int, *, seed: int, round_number: int) -> list[str]:
    """A uniform random sample of ``size`` of ``candidates`` (all of them if fewer), without
    replacement, the same for the same ``(seed, round_number)``; in draw order."""
    ranked = sorted(set(candidates), key=lambda c: (selection_key(seed, round_number, c), c))
    return ranked[: max(size, 0)]


@dataclass(frozen=True)
class Cohort:
    """The robots round ``round`` trains with."""

    round: int
    members: frozenset[str]


@dataclass(frozen=True, kw_only=True)
class Sampler:
    """Draws and refills cohorts for one server's ``sample``, ``sample_seed`` and
    ``min_battery`` (``ServerConfig``); ``minimum`` is the fewest robots a round can close
    with (a cohort takes at least that many while they are available)."""

    sample: SampleSpec
    seed: int = 0
    min_battery: float = 0.0
    minimum: int = 1

    def open(
        self, round_number: int, available: Collection[str], reported: Collection[str] = ()
    ) -> Cohort:
        """The cohort of a round that opens with ``available`` robots available. Robots that
        already ``reported`` for it (a server restarted with sampling newly on) are members."""
        return self._fill(Cohort(round_number, frozenset(reported)), available, reported)

    def refill(
        self, cohort: Cohort, available: Collection[str], reported: Collection[str]
    ) -> Cohort | None:
        """``cohort`` after the robots available changed (None: unchanged). Members that
        reported stay; the others stay while available; empty places are filled in key
        order from the available robots."""
        new = self._fill(cohort, available, reported)
        return None if new == cohort else new

    def short(self, cohort: Cohort) -> bool:
        """Whether ``cohort`` has fewer robots than ``sample`` asks for, or than a round needs
        to close (too few available)."""
        size = len(cohort.members)
        return size < self.minimum or (isinstance(self.sample, int) and size < self.sample)

    def wanted(self, available: int) -> int:
        """The cohort size for ``available`` robots: what ``sample`` asks for, at least
        ``minimum``, at most ``available``."""
        return max(cohort_size(self.sample, available), min(self.minimum, available))

    def grow(self, cohort: Cohort, available: Collection[str], count: int) -> Cohort | None:
        """``cohort`` with up to ``count`` more robots, the next available non-members in key
        order (None: nobody to add)."""
        extra = select(
            set(available) - cohort.members, count, seed=self.seed, round_number=cohort.round
        )
        return Cohort(cohort.round, cohort.members | set(extra)) if extra else None

    def _fill(
        self, cohort: Cohort, available: Collection[str], reported: Collection[str]
    ) -> Cohort:
        reported_set: Set[str] = set(reported)
        available_set: Set[str] = set(available)
        keep = {m for m in cohort.members if m in reported_set or m in available_set}
        wanted = self.wanted(len(available_set | keep))
        members = set(keep)
        if len(keep) < wanted:
            members.update(
                select(
                    available_set - keep,
                    wanted - len(keep),
                    seed=self.seed,
                    round_number=cohort.round,
                )
            )
        return Cohort(cohort.round, frozenset(members))

    def encode(self, cohort: Cohort) -> str:
        """The cohort as stored (JSON, with the options that drew it)."""
        return json.dumps(
            {
                "round": cohort.round,
                "members": sorted(cohort.members),
                "sample": self.sample,
                "seed": self.seed,
            }
        )

    def decode(self, text: str | None, round_number: int) -> Cohort | None:
        """The stored cohort if it is round ``round_number``'s and was drawn with these
        options (None otherwise: the caller draws afresh)."""
        if not text:
            return None
        try:
            data = json.loads(text)
            if (
                data["round"] != round_number
                or data["sample"] != self.sample
                or type(data["sample"]) is not type(self.sample)
                or data["seed"] != self.seed
            ):
                return None
            return Cohort(round_number, frozenset(map(str, data["members"])))
        except (ValueError, KeyError, TypeError):
            return None
