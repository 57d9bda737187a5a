"""The CAN bridge: a mobile base on a CAN bus, through python-can and a DBC file.

The frames are described by a DBC (``fedrl_base.dbc`` in this package unless ``dbc`` names
another), so a base with other IDs or scalings is a different file, not different code. What
the bridge needs from it, by message and signal name:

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

Steps run in real time over the newest odometry pair, a Pose and the Motion that follows it;
the bridge streams the command in force at ``command_rate`` and zero whenever nobody drives,
with the safety rules of :mod:`bridges.realtime`; ``reset`` raises
:class:`~bridges.ResetNotSupportedError` (``recover`` backs the base away from what it
touches). ``close`` sends a zero command and shuts the bus.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from typing import Any

from bridges.base import RobotState
from bridges.geometry import wrap_angle
from bridges.options import build_options, require
from bridges.realtime import RealtimeBridge, RealtimeConfig

try:
    import can
    import cantools.database
    from cantools.database.can import Database, Message
    from cantools.database.errors import Error as CantoolsError
except ImportError as exc:  # the registry turns this into "install fedrl[can]"
    raise ModuleNotFoundError(
        f"the can bridge needs python-can and cantools: {exc}", name=exc.name or "can"
    ) from exc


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
    """A frame's signals as floats (scaled, choices not applied)."""
    values = message.decode(bytes(data), decode_choices=False)
    assert isinstance(values, dict)
    return {k: float(v) for k, v in values.items() if isinstance(v, int | float)}


@dataclass(frozen=True, kw_only=True)
class CanConfig(RealtimeConfig):
    """Options of the ``"can"`` bridge (the ``[bridge]`` section with ``type = "can"``)."""

    interface: str = "socketcan"
    """python-can interface: ``socketcan``, ``pcan``, ``kvaser``, ``udp_multicast``, ..."""
    channel: str = "can0"
    """The interface's channel (``can0``; a multicast group for ``udp_multicast``)."""
    bitrate: int = 0
    """Bus bitrate to set, bit/s; 0 leaves the interface as configured (socketcan: by ``ip``)."""
    dbc: str = ""
    """DBC file describing the frames; empty: this package's ``fedrl_base.dbc``."""
    command_message: str = "Command"
    pose_message: str = "Pose"
    motion_message: str = "Motion"

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self.bitrate >= 0, "bitrate", "must be >= 0", self.bitrate)
        require(bool(self.interface), "interface", "must not be empty", self.interface)


class CanBridge(RealtimeBridge):
    """A base on a CAN bus. Options: :class:`CanConfig`."""

    name = "can"

    def __init__(self, **options: Any) -> None:
        config = build_options(CanConfig, options, owner="bridge 'can'")
        super().__init__(config)
        self.config = config
        path = config.dbc or default_dbc()
        try:
            self._cmd_msg, self._pose_msg, self._motion_msg = load_frames(
                path, config.command_message, config.pose_message, config.motion_message
            )
        except ValueError as exc:
            raise ValueError(f"bridge 'can': {exc}") from exc
        self._pending_pose: dict[str, float] | None = None
        self._counter = 0
        kwargs: dict[str, Any] = {"interface": config.interface, "channel": config.channel}
        if config.bitrate:
            kwargs["bitrate"] = config.bitrate
        try:
            self._bus = can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise ValueError(
                f"bridge 'can': cannot open {config.interface!r} channel {config.channel!r}: {exc}"
            ) from exc
        self._notifier = can.Notifier(self._bus, [self._on_frame], timeout=0.1)
        self._start_stream()

    def _on_frame(self, msg: Any) -> None:
        """Receive thread: a Motion frame completes the odometry sample its Pose began."""
        if msg.is_error_frame or msg.is_remote_frame:
            return
        if msg.arbitration_id == self._pose_msg.frame_id:
            self._pending_pose = decode(self._pose_msg, msg.data)
        elif msg.arbitration_id == self._motion_msg.frame_id and self._pending_pose is not None:
            motion = decode(self._motion_msg, msg.data)
            pose, self._pending_pose = self._pending_pose, None
            self._note_contact(bool(motion["contact"]))
            self._odometry_arrived((pose, motion, float(msg.timestamp)))

    # -- RealtimeBridge hooks --------------------------------------------------------------------

    def _send(self, linear: float, angular: float) -> None:
        self._counter = (self._counter + 1) % 256
        data = self._cmd_msg.encode(
            {"linear": linear, "angular": angular, "counter": self._counter}, strict=True
        )
        self._bus.send(
            can.Message(
                arbitration_id=self._cmd_msg.frame_id,
                data=data,
                is_extended_id=self._cmd_msg.is_extended_frame,
            )
        )

    def _source(self) -> tuple[str, str]:
        return (
            f"({self._pose_msg.name} + {self._motion_msg.name} frames) on "
            f"{self.config.interface} {self.config.channel!r}",
            "is the base powered and on this bus?",
        )

    def _to_state(self, sample: Any, collided: bool) -> RobotState:
        pose, motion, stamp = sample
        return RobotState(
            x=pose["x"],
            y=pose["y"],
            yaw=wrap_angle(motion["yaw"]),
            linear=motion["linear"],
            angular=motion["angular"],
            collided=collided,
            stamp=stamp,
        )

    def _shutdown(self) -> None:
        self._notifier.stop(timeout=1.0)
        self._bus.shutdown()
