"""Profile ``dbc`` (the default): a base whose frames a DBC file describes.

The frames are described by a DBC (``fedrl_base.dbc`` in this package unless ``dbc`` names
another), so a base with other IDs or scalings is a different file, not different code. What
the profile needs from it, by message and signal name:

=============  =============================================  ====================
message        signals                                        direction
=============  =============================================  ====================
``Command``    ``linear`` (m/s), ``angular`` (rad/s),          bridge -> base, at
               ``counter``                                    ``command_rate``
``Pose``       ``x``, ``y`` (m, odometry frame)                base -> bridge
``Motion``     ``yaw`` (rad), ``linear``, ``angular``,         base -> bridge, right
               ``contact`` (1 while the bumper is pressed),   after its ``Pose``
               ``counter``
=============  =============================================  ====================

A Motion frame completes the odometry sample its Pose began. A frame that does not decode
(wrong length, a multiplexer value the DBC does not know) or a Motion without its Pose is
rejected. The Motion ``counter`` (an N-bit unsigned signal, wrapping from 2**N - 1 to 0) must
be ahead of the last accepted one by 1 to 2**(N-1), modulo 2**N: one that repeats it (a stale or
duplicated frame) or is behind it (out of order, replayed) is rejected; one ahead by more than
1 (frames lost on the way) is counted and logged and the sample is used. A base that restarts
its counter is rejected until its counter is ahead again (at most 2**(N-1) frames: odometry
stops meanwhile and ``odom_timeout`` stops the base).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from importlib import resources
from typing import Any

import can
import cantools.database
from cantools.database.can import Database, Message
from cantools.database.errors import Error as CantoolsError

from bridges.real_robot.profile import MalformedFrame, Odometry, Profile, ProfileOptions

log = logging.getLogger("bridges")


def default_dbc() -> str:
    """Path of the DBC shipped with this package (the frames described above)."""
    return str(resources.files("bridges.real_robot").joinpath("fedrl_base.dbc"))


_SIGNALS = {
    "command": ("linear", "angular", "counter"),
    "pose": ("x", "y"),
    "motion": ("yaw", "linear", "angular", "contact", "counter"),
}


def load_frames(
    path: str, command: str, pose: str, motion: str
) -> tuple[Message, Message, Message]:
    """The command, pose and motion messages of the DBC at ``path`` (``ValueError`` naming the
    file if it cannot be read or lacks a message or signal the bridge needs)."""
    try:
        db = cantools.database.load_file(path)
        if not isinstance(db, Database):
            raise ValueError("not a CAN database")
        frames = tuple(db.get_message_by_name(n) for n in (command, pose, motion))
    except (OSError, KeyError, ValueError, CantoolsError) as exc:
        raise ValueError(f"dbc {path!r}: {exc}") from exc
    for message, signals in zip(frames, _SIGNALS.values(), strict=True):
        missing = sorted(set(signals) - {s.name for s in message.signals})
        if missing:
            raise ValueError(f"dbc {path!r}: message {message.name} lacks signals {missing}")
    return frames[0], frames[1], frames[2]


def decode(message: Message, data: bytes | bytearray) -> dict[str, float]:
    """A frame's signals as floats (scaled, choices not applied); :class:`MalformedFrame` if
    the data does not decode as ``message``."""
    try:
        values = message.decode(bytes(data), decode_choices=False)
    except (CantoolsError, ValueError, KeyError, IndexError) as exc:
        raise MalformedFrame(
            f"{message.name} frame 0x{message.frame_id:X} [{len(data)} bytes] does not decode: "
            f"{exc or type(exc).__name__}"
        ) from exc
    if not isinstance(values, dict):  # pragma: no cover - cantools returns a dict here
        raise MalformedFrame(f"{message.name}: unexpected decode result {values!r}")
    return {k: float(v) for k, v in values.items() if isinstance(v, int | float)}


@dataclass(frozen=True, kw_only=True)
class DbcOptions(ProfileOptions):
    """Keys of ``[bridge]`` for ``profile = "dbc"``."""

    dbc: str = ""
    """DBC file describing the frames; empty: this package's ``fedrl_base.dbc``."""
    command_message: str = "Command"
    pose_message: str = "Pose"
    motion_message: str = "Motion"


class DbcProfile(Profile):
    """The frames of a DBC file (see the module docstring)."""

    name = "dbc"
    options = DbcOptions

    def __init__(self, options: Any, link: Any, *, odom_timeout: float) -> None:
        super().__init__(options, link, odom_timeout=odom_timeout)
        opts: DbcOptions = options
        path = opts.dbc or default_dbc()
        self._cmd, self._pose, self._motion = load_frames(
            path, opts.command_message, opts.pose_message, opts.motion_message
        )
        self._pending: dict[str, float] | None = None
        self._counter = 0
        self._motion_counter: int | None = None
        """The counter of the last Motion frame accepted."""
        self._counter_modulo = 2 ** self._motion.get_signal_by_name("counter").length
        self.counter_gaps = 0
        """Motion frames whose counter skipped values (frames lost between base and bridge)."""

    @property
    def source(self) -> str:
        return f"{self._pose.name} + {self._motion.name} frames"

    def command(self, linear: float, angular: float) -> list[can.Message]:
        self._counter = (self._counter + 1) % 256
        data = self._cmd.encode(
            {"linear": linear, "angular": angular, "counter": self._counter}, strict=True
        )
        return [
            can.Message(
                arbitration_id=self._cmd.frame_id,
                data=data,
                is_extended_id=self._cmd.is_extended_frame,
            )
        ]

    def on_frame(self, msg: can.Message) -> None:
        if msg.arbitration_id == self._pose.frame_id:
            self._pending = None  # a Pose that does not decode must not pair with a Motion
            self._pending = decode(self._pose, msg.data)
        elif msg.arbitration_id == self._motion.frame_id:
            motion = decode(self._motion, msg.data)
            pose, self._pending = self._pending, None
            if pose is None:
                raise MalformedFrame(f"{self._motion.name} frame without its {self._pose.name}")
            self._check_counter(int(motion["counter"]))
            self.link.contact(bool(motion["contact"]))
            self.link.odometry(
                Odometry(
                    x=pose["x"],
                    y=pose["y"],
                    yaw=motion["yaw"],
                    linear=motion["linear"],
                    angular=motion["angular"],
                    stamp=float(msg.timestamp),
                )
            )

    def _check_counter(self, counter: int) -> None:
        last, modulo = self._motion_counter, self._counter_modulo
        if last is not None:
            ahead = (counter - last) % modulo
            if ahead == 0:
                raise MalformedFrame(
                    f"{self._motion.name} counter {counter} repeats the last accepted one "
                    "(a stale or duplicated frame)"
                )
            if ahead > modulo // 2:
                raise MalformedFrame(
                    f"{self._motion.name} counter {counter} is behind the last accepted one, "
                    f"{last} (a frame out of order or replayed)"
                )
        self._motion_counter = counter
        skipped = 0 if last is None else (counter - last - 1) % modulo
        if skipped:
            self.counter_gaps += 1
            log.warning(
                "can: %s counter jumped from %d to %d: %d odometry frame(s) lost",
                self._motion.name,
                last,
                counter,
                skipped,
            )
