"""The CAN bridge: a mobile base on a CAN bus, through python-can and a profile of the base.

``profile`` in ``[bridge]`` says how the base is driven (:mod:`bridges.real_robot.profile`):

* ``dbc`` (default): frames described by a DBC file (:mod:`bridges.real_robot.dbc`);
* ``agilex``: AgileX UGV protocol v2 bases, Scout, Scout Mini, Tracer, Hunter, Ranger Mini
  (:mod:`bridges.real_robot.agilex`);
* ``cia402``: a differential base on two CiA 402 motor drives over CANopen
  (:mod:`bridges.real_robot.cia402`).

Whatever the profile, the bridge streams the command in force at ``command_rate`` and zero
whenever nobody drives, with the safety rules of :mod:`bridges.realtime`; ``reset`` raises
:class:`~bridges.ResetNotSupportedError` (``recover`` backs the base away from what it
touches). On top of them, the bus itself is watched:

* a frame the profile cannot use (wrong length, an unknown value, a counter out of order) is
  counted (:attr:`CanBridge.frames_rejected`) and logged; it never stops the receive thread;
* an error frame reporting bus-off, more than ``max_error_frames`` error frames within a
  second, a receive error and a failed send (a full transmit queue, a closed interface) are a
  fault: the base is commanded to stand still and every step raises
  :class:`~bridges.BridgeError` naming it;
* ``close`` sends a zero command, runs the profile's disable sequence and shuts the bus; a
  profile start that fails (a drive that does not enable) runs the disable sequence too, so
  what it got done (another drive already enabled) is undone.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from bridges.base import RobotState
from bridges.geometry import wrap_angle
from bridges.options import build_options, require, require_choice
from bridges.real_robot.profile import Link, MalformedFrame, Odometry, Profile, option_names
from bridges.realtime import RealtimeBridge, RealtimeConfig

try:
    import can

    from bridges.real_robot.dbc import DbcProfile
except ImportError as exc:  # the registry turns this into "install fedrl[can]"
    raise ModuleNotFoundError(
        f"the can bridge needs python-can and cantools: {exc}", name=exc.name or "can"
    ) from exc

log = logging.getLogger("bridges")

PROFILES = ("dbc", "agilex", "cia402")
SEND_TIMEOUT = 0.05
"""Seconds a send may wait for room in the transmit queue before it counts as failed."""
CAN_ERR_BUSOFF = 0x40
"""SocketCAN error class (in the error frame's identifier): the controller went bus-off."""
_STAMP_TRUSTED = 5.0
"""A frame timestamp within this many seconds of the host's wall clock is on that clock."""
_LOG_FIRST = 10
_LOG_EVERY = 100


def profile_class(name: str) -> type[Profile]:
    """The profile registered as ``name`` (its module imported now)."""
    require_choice("profile", name, PROFILES)
    if name == "agilex":
        from bridges.real_robot.agilex import AgilexProfile

        return AgilexProfile
    if name == "cia402":
        try:
            from bridges.real_robot.cia402 import Cia402Profile
        except ImportError as exc:
            raise ValueError(
                f"profile 'cia402' needs the canopen package: pip install 'fedrl[can]' ({exc})"
            ) from exc
        return Cia402Profile
    return DbcProfile


@dataclass(frozen=True, kw_only=True)
class CanConfig(RealtimeConfig):
    """Options every ``"can"`` bridge has (``[bridge]`` with ``type = "can"``); the profile's
    own keys are in its options class (:func:`parse_options` splits a section)."""

    profile: str = "dbc"
    """How the base is driven: ``dbc``, ``agilex`` or ``cia402``."""
    interface: str = "socketcan"
    """python-can interface: ``socketcan``, ``pcan``, ``kvaser``, ``udp_multicast``, ..."""
    channel: str = "can0"
    """The interface's channel (``can0``; a multicast group for ``udp_multicast``)."""
    bitrate: int = 0
    """Bus bitrate to set, bit/s; 0 leaves the interface as configured (socketcan: by ``ip``)."""
    max_error_frames: int = 10
    """Error frames tolerated within one second before the bridge stops the base and fails
    (a healthy bus has none; single ones happen when a cable is plugged). Bus-off always
    fails at once."""

    def __post_init__(self) -> None:
        super().__post_init__()
        require_choice("profile", self.profile, PROFILES)
        require(self.bitrate >= 0, "bitrate", "must be >= 0", self.bitrate)
        require(bool(self.interface), "interface", "must not be empty", self.interface)
        require(
            self.max_error_frames >= 0, "max_error_frames", "must be >= 0", self.max_error_frames
        )


def parse_options(options: dict[str, Any]) -> tuple[CanConfig, Any, type[Profile]]:
    """Split a ``[bridge]`` section into the common options, the profile's options and the
    profile class; ``ValueError`` naming any key neither knows, or a bad value."""
    name = options.get("profile", "dbc")
    if not isinstance(name, str):
        raise ValueError(f"profile: expected a string, got {name!r}")
    cls = profile_class(name)
    common = set(option_names(CanConfig))
    own = set(option_names(cls.options))
    owner = f"profile {name!r}"
    unknown = sorted(set(options) - common - own)
    if unknown:
        raise ValueError(
            f"unknown option{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}; "
            f"options of every can bridge: {', '.join(option_names(CanConfig))}; "
            f"of profile {name!r}: {', '.join(option_names(cls.options)) or 'none'}"
        )
    shared = {k: v for k, v in options.items() if k in common}
    shared.setdefault("command_rate", cls.default_rate)
    config = build_options(CanConfig, shared, owner=owner)
    require(
        config.command_rate >= cls.min_rate,
        "command_rate",
        f"must be at least {cls.min_rate:g} Hz for profile {name!r} (its base stops when "
        "commands come less often)",
        config.command_rate,
    )
    profile_options = build_options(
        cls.options, {k: v for k, v in options.items() if k in own}, owner=owner
    )
    return config, profile_options, cls


class _Receiver(can.Listener):
    """The Notifier's listener: hands frames to the bridge, and receive errors too (so the
    Notifier keeps its thread running)."""

    def __init__(self, bridge: CanBridge) -> None:
        self._bridge = bridge

    def on_message_received(self, msg: can.Message) -> None:
        self._bridge._on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        self._bridge._note_fault(f"receiving from the bus failed: {exc}")
        time.sleep(0.1)  # an interface that went down fails every recv at once: do not spin

    def stop(self) -> None:
        pass


class CanBridge(RealtimeBridge):
    """A base on a CAN bus. Options: :class:`CanConfig` and the profile's options."""

    name = "can"

    def __init__(self, **options: Any) -> None:
        try:
            config, profile_options, cls = parse_options(options)
        except ValueError as exc:
            raise ValueError(f"bridge 'can': {exc}") from exc
        super().__init__(config)
        self.config = config
        self.frames_rejected = 0
        """Frames the profile could not use (malformed, unexpected, out of order)."""
        self.error_frames = 0
        """Error frames seen on the bus."""
        self._error_times: deque[float] = deque()
        self._quit = threading.Event()
        link = Link(
            send=self._send_frame,
            odometry=self._odometry_from_bus,
            contact=self._note_contact,
            estop=self._note_estop,
            fault=self._note_fault,
        )
        try:
            self.profile = cls(profile_options, link, odom_timeout=config.odom_timeout)
        except ValueError as exc:
            raise ValueError(f"bridge 'can': {exc}") from exc
        self._bus = self._open_bus(config)
        self._notifier = can.Notifier(self._bus, [_Receiver(self)], timeout=0.1)
        self._supervisor: threading.Thread | None = None
        try:
            self.profile.start()
        except BaseException:
            # whatever the start got done (a drive already enabled) is undone, best effort
            self._disable()
            self._notifier.stop(timeout=1.0)
            self._bus.shutdown()
            raise
        if cls.supervise_period > 0:
            self._supervisor = threading.Thread(
                target=self._supervise, name="can-supervisor", daemon=True
            )
            self._supervisor.start()
        self._start_stream()

    @staticmethod
    def _open_bus(config: CanConfig) -> Any:
        kwargs: dict[str, Any] = {"interface": config.interface, "channel": config.channel}
        if config.bitrate:
            kwargs["bitrate"] = config.bitrate
        try:
            return can.ThreadSafeBus(**kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise ValueError(
                f"bridge 'can': cannot open {config.interface!r} channel {config.channel!r}: {exc}"
            ) from exc

    def _send_frame(self, msg: can.Message) -> None:
        try:
            self._bus.send(msg, timeout=SEND_TIMEOUT)
        except can.CanError as exc:
            raise can.CanOperationError(
                f"cannot send frame 0x{msg.arbitration_id:X} on {self.config.interface} "
                f"{self.config.channel!r}: {exc} (a full transmit queue, a bus-off controller "
                "or an interface that is down?)"
            ) from exc

    # -- the receive thread ----------------------------------------------------------------------

    def _on_frame(self, msg: can.Message) -> None:
        """Every frame from the bus (Notifier thread); nothing raised here escapes."""
        if msg.is_error_frame:
            self._on_error_frame(msg)
            return
        if msg.is_remote_frame:
            return
        try:
            self.profile.on_frame(msg)
        except MalformedFrame as exc:
            self._reject(msg, str(exc))
        except Exception as exc:  # a profile bug must not stop the receive thread either
            log.exception(
                "can: profile %s failed on frame 0x%X", self.profile.name, msg.arbitration_id
            )
            self._reject(msg, f"{type(exc).__name__}: {exc}")

    def _odometry_from_bus(self, sample: Odometry) -> None:
        """A profile's odometry sample, aged by the bus timestamp of the frame that completed it.

        python-can timestamps frames on the host's wall clock when they arrive (the kernel's for
        SocketCAN, the driver's for USB adapters); the Notifier thread can hand a frame over
        well after that on a busy computer, and a frame the base sent before a step's command
        must not count as odometry after it. A timestamp far from the host's clock (an adapter
        that stamps with its own counter) says nothing about age: arrival time is used then."""
        age = time.time() - sample.stamp
        self._odometry_arrived(sample, age if -_STAMP_TRUSTED < age < _STAMP_TRUSTED else 0.0)

    def _reject(self, msg: can.Message, why: str) -> None:
        self.frames_rejected += 1
        n = self.frames_rejected
        if n <= _LOG_FIRST or n % _LOG_EVERY == 0:
            log.warning(
                "can: frame 0x%X [%d bytes %s] rejected: %s (%d rejected so far)",
                msg.arbitration_id,
                len(msg.data),
                bytes(msg.data).hex(" "),
                why,
                n,
            )

    def _on_error_frame(self, msg: can.Message) -> None:
        self.error_frames += 1
        detail = f"error frame class 0x{msg.arbitration_id:X} data {bytes(msg.data).hex(' ')}"
        if msg.arbitration_id & CAN_ERR_BUSOFF:
            self._note_fault(
                f"the CAN controller went bus-off ({detail}): check wiring, termination and "
                "bitrate, then restart the interface"
            )
            return
        now = time.monotonic()
        self._error_times.append(now)
        while self._error_times and self._error_times[0] < now - 1.0:
            self._error_times.popleft()
        if self.error_frames <= _LOG_FIRST or self.error_frames % _LOG_EVERY == 0:
            log.warning("can: %s (%d so far)", detail, self.error_frames)
        if len(self._error_times) > self.config.max_error_frames:
            self._note_fault(
                f"{len(self._error_times)} error frames within one second (last: {detail}; "
                f"max_error_frames={self.config.max_error_frames}): the bus is unhealthy "
                "(is the base powered? wiring, termination, bitrate?)"
            )

    def _supervise(self) -> None:
        period = self.profile.supervise_period
        while not self._quit.wait(period):
            try:
                self.profile.supervise(time.monotonic())
            except Exception:
                log.exception("can: profile %s supervision failed", self.profile.name)

    # -- RealtimeBridge hooks --------------------------------------------------------------------

    def _send(self, linear: float, angular: float) -> None:
        for msg in self.profile.command(linear, angular):
            self._send_frame(msg)

    def _source(self) -> tuple[str, str]:
        return (
            f"({self.profile.source}) on {self.config.interface} {self.config.channel!r}",
            "is the base powered and on this bus?",
        )

    def _stale_sensors(self, now: float) -> str | None:
        return self.profile.stale(time.monotonic())

    def _to_state(self, sample: Any, collided: bool) -> RobotState:
        odo: Odometry = sample
        return RobotState(
            x=odo.x,
            y=odo.y,
            yaw=wrap_angle(odo.yaw),
            linear=odo.linear,
            angular=odo.angular,
            collided=collided,
            stamp=odo.stamp,
        )

    def _shutdown(self) -> None:
        self._quit.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout=2.0)
        self._disable()
        self._notifier.stop(timeout=1.0)
        self._bus.shutdown()

    def _disable(self) -> None:
        """The profile's disable sequence, with the receive thread still running (a profile may
        wait for what the base reports); it must not raise, and a bug in it does not stop the
        bus from closing."""
        try:
            self.profile.stop()
        except Exception:
            log.exception("can: profile %s: disable sequence failed", self.profile.name)
