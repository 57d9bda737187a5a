"""What the bridges to real bases share (``ros2``, ``can``): a command stream the bridge owns,
real-time steps over odometry that arrives on its own thread, and the safety rules.

**The command stream.** From the moment it opens, the bridge re-sends the command in force at
``command_rate`` from a thread of its own, so a base with a command timeout never stutters, and
that command is **zero** whenever nobody is driving:

* a step's command holds for its control period and one more; if no step follows by then
  (the robot is training, checkpointing, waiting for the server, between episodes), zero;
* :meth:`~bridges.RobotBridge.halt` (the task calls it at every episode end): zero at once;
* odometry older than ``odom_timeout``: zero, and the step raises
  :class:`~bridges.FeedbackLostError` (the task truncates the episode with that reason);
* an emergency stop (a subclass calls :meth:`RealtimeBridge._note_estop`): zero for as long as
  it is engaged; a step raises :class:`~bridges.EmergencyStopError`;
* a fault the base or the bus reports (a subclass calls :meth:`RealtimeBridge._note_fault`):
  zero from then on, and every step raises a :class:`~bridges.BridgeError` naming it;
* the bumper starting to touch something: the command in force is dropped at once;
* leaving the geofence (``max_distance`` from where the bridge first saw the base): zero, and
  :class:`~bridges.GeofenceError`;
* any exception in a step, and :meth:`~bridges.RobotBridge.close` (SIGINT / SIGTERM close the
  bridge through ``fedclient``): zero.

**No blocking I/O under the stream's lock.** The stream's rules run under one lock
(``self._cond``) that the receive thread, the steps and the watchdog share; the command they
decide is put on the wire by a sender thread of the bridge's own, outside that lock. Sending
can block (rclpy's ``publish`` with Fast DDS's shared-memory transport waits a second or two
on a subscriber that is frozen holding a lock of the transport), and a send under the lock
would freeze odometry, the emergency stop, the steps and the watchdog's zero with it. The
stream hands each command to the sender in a one-slot mailbox: a newer command replaces one
not sent yet, so after a stall the base gets the newest command at once, never a backlog.
``close`` waits (up to :data:`_ZERO_WAIT`) for its zero to go out before it releases the
transport; ``halt`` waits up to a control period (a send that blocks must not hold up the end
of an episode or a failed step for longer); the watchdog's zeros only hand theirs over. A zero
not sent by then still goes out next: only a newer command can replace it.

**The status** (:attr:`~bridges.RobotBridge.status`, and what listeners are given) shows the
gravest condition that holds: a latched fault over everything (it lasts until close), then
an engaged emergency stop over the rest. An emergency stop's release shows again what it
covered if that still holds (an operator still needed, odometry lost and not driven since, a
recovery going on), else ``ok``: an operator never reads ``ok`` over a fault or a wait for
them.

Status listeners (:meth:`RealtimeBridge.add_status_listener`) are kept off that lock the same
way: a status change is only recorded under it, and a status thread of the bridge's own calls
the listeners, one change at a time and in order, without it. A listener may block (the
``ros2`` bridge publishes each change on ``status_topic``, a DDS publish that can block like a
command's; a user's may do anything): it holds up nothing but the listeners' calls after it. At
most :data:`_STATUS_BACKLOG` changes wait for a listener that blocks; older ones are dropped
(logged), so one stuck for good cannot grow the backlog without bound. ``close`` gives the
listeners the changes still pending (it waits up to :data:`_STATUS_WAIT`, then logs what it
drops) before it releases the transport.

A process that is SIGKILLed sends nothing more: the base's own command timeout is then the
only thing that stops it, which is why it must be switched on (README, "Running on a real ROS 2
robot").

**Steps** send the command, let one control period pass on the wall clock and return the
newest odometry received after the command went out. A collision is reported when the bumper
was pressed at any moment of the period.

**No episode starts in contact.** Such a base cannot teleport, so ``reset`` raises
:class:`~bridges.ResetNotSupportedError` and the task calls
:meth:`~bridges.RobotBridge.recover` instead: it waits for an emergency stop to clear, backs
away from what the base touches (the obstacle's side taken from the range readings where
there are any, else assumed ahead: the only way the task's actions drive), turns away from it,
returns inside the geofence, and checks the base is clear. If it cannot get clear in
``recovery_attempts`` tries it stops, logs that it needs an operator, reports the
``operator_needed`` status and waits up to ``operator_wait`` seconds for someone to clear it
before raising :class:`~bridges.RecoveryError`: the episode never starts against an obstacle.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from abc import abstractmethod
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from bridges.base import (
    BridgeError,
    BridgeStatus,
    BridgeTimeoutError,
    EmergencyStopError,
    FeedbackLostError,
    GeofenceError,
    RecoveryError,
    RobotBridge,
    RobotState,
)
from bridges.geometry import Arena, wrap_angle
from bridges.layouts import LAYOUTS, make_layout
from bridges.options import check_field_types, require, require_choice, require_positive

log = logging.getLogger("bridges")

_ZERO = (0.0, 0.0)
_EPSILON = 1e-6
"""Seconds below which two times of the bridge's clock count as equal (a simulated clock is
a grid of ticks: its sums must not miss a due time by a rounding error)."""
_STALL_STEPS = 3
"""A recovery drive that moved less than a tenth of its command over this many periods has
stalled against something and is given up."""
_WAIT_LOG_EVERY = 10.0
"""Seconds between the log lines of a wait for an operator or an emergency stop to clear."""
_ZERO_WAIT = 2.0
"""Seconds ``close`` waits (wall clock) for its zero command to be on the wire before it logs
that it is not and releases the transport (a send that blocks: "No blocking I/O" above)."""
_STATUS_BACKLOG = 100
"""Status changes kept for the listeners while one of them blocks; when more come, the oldest
are dropped (and counted in the log): the newest are what an operator needs."""
_RESUMED_AFTER_ESTOP = frozenset({"feedback_lost", "recovering", "operator_needed"})
"""States an emergency stop covers that its release shows again: conditions that last past it
(each is set again, or cleared, by what it waits for). Any other comes back as ``ok``."""
_STATUS_WAIT = 1.0
"""Seconds ``close`` waits (wall clock) for the status listeners to be given the changes still
pending; it then logs what they missed, and drops it."""


@dataclass(frozen=True, kw_only=True)
class RealtimeConfig:
    """The options every real-time bridge has (its own options dataclass extends this)."""

    period: float = 0.2
    """Control period, wall-clock seconds per ``step``."""
    max_linear: float = 1.0
    """Speed limit of commands, m/s (set it to the base's real limit)."""
    max_angular: float = 3.0
    """Yaw-rate limit of commands, rad/s."""
    command_rate: float = 20.0
    """Hz at which the bridge re-sends the command in force (zero when nobody drives). 20 Hz
    suits common bases: ros2_control's diff_drive_controller and AgileX bases stop after
    0.5 s without a command."""
    odom_timeout: float = 0.5
    """Odometry older than this (seconds) stops the base and interrupts the episode; a step
    also waits at most this long after its period for odometry newer than its command."""
    startup_timeout: float = 10.0
    """How long the bridge waits for the base's first odometry (a driver, or a simulator,
    that is still starting) before it says the base does not answer, seconds."""
    robot_radius: float = 0.25
    """Radius of a disc covering the base's footprint, metres."""
    max_distance: float = 0.0
    """Geofence: the base is stopped and the episode interrupted when it gets farther than
    this from where the bridge first saw it, metres (0: no geofence)."""
    recovery_distance: float = 0.3
    """How far ``recover`` backs away from an obstacle the base touches, metres."""
    recovery_speed: float = 0.1
    """Speed of recovery motions, m/s (at most ``max_linear``)."""
    recovery_turn: float = math.pi / 2
    """How far ``recover`` turns away from the obstacle after backing off, radians."""
    recovery_clearance: float = 0.05
    """The base counts as clear when no range reading is closer than ``robot_radius`` plus
    this, metres (and the bumper is released)."""
    recovery_attempts: int = 3
    """Back-off manoeuvres tried before the bridge stops and asks for an operator."""
    operator_wait: float = 600.0
    """Seconds to wait for an operator to clear a stuck base (or release an emergency stop)
    before ``recover`` raises ``RecoveryError``."""
    layout: str = ""
    """The site, if it is one of ``bridges.layouts`` (``empty``, ``default``, ``maze``, ...)
    measured in the base's odometry frame, centre at the origin; the task then places targets
    in its free space. Empty: the world is unknown (the task uses an open square)."""
    layout_seed: int = 0
    """Seed of a ``random`` layout."""
    arena_size: float = 4.0
    """Side of the site's square, metres (with ``layout``)."""

    def __post_init__(self) -> None:
        check_field_types(self)
        for key in (
            "period",
            "max_linear",
            "max_angular",
            "command_rate",
            "odom_timeout",
            "startup_timeout",
            "robot_radius",
            "recovery_speed",
            "operator_wait",
            "arena_size",
        ):
            require_positive(key, getattr(self, key))
        for key in ("max_distance", "recovery_distance", "recovery_turn", "recovery_clearance"):
            value = getattr(self, key)
            require(math.isfinite(value) and value >= 0, key, "must be a finite number >= 0", value)
        require(
            self.recovery_speed <= self.max_linear,
            "recovery_speed",
            f"must not exceed max_linear ({self.max_linear})",
            self.recovery_speed,
        )
        require(
            self.recovery_attempts >= 1, "recovery_attempts", "must be >= 1", self.recovery_attempts
        )
        if self.layout:
            require_choice("layout", self.layout, LAYOUTS)


class RealtimeBridge(RobotBridge):
    """Base class: subclasses put commands on the wire (:meth:`_send`, on the sender thread),
    turn an odometry sample into a state (:meth:`_to_state`), call :meth:`_odometry_arrived`,
    :meth:`_note_contact` and :meth:`_note_estop` from their receive thread, and call
    :meth:`_start_stream` once their transport is up (the end of their ``__init__``)."""

    can_reset = False

    def __init__(self, config: RealtimeConfig) -> None:
        super().__init__(
            period=config.period,
            max_linear=config.max_linear,
            max_angular=config.max_angular,
            step_timeout=config.odom_timeout,
        )
        self._rt = config
        self._arena = (
            make_layout(
                config.layout,
                size=config.arena_size,
                seed=config.layout_seed,
                passage=2 * (config.robot_radius + 0.1),
            )
            if config.layout
            else None
        )
        self._cond = threading.Condition()
        # odometry and contact (written by the receive thread)
        self._sample: Any = None
        self._received = -math.inf
        self._home: tuple[float, float] | None = None
        self._touching = False
        self._contact_since_step = False
        # the command stream (all under self._cond)
        self._wanted = _ZERO
        self._lease = -math.inf
        """Until when (monotonic) the wanted command holds; ``inf`` while a step runs."""
        self._step_end = -math.inf
        """When the period of the latest step ends."""
        self._lockstep = False
        """Set by a subclass whose clock is a simulator's that advances with its commands."""
        self._clock_epoch = 0
        """Counts the clock's jumps back (:meth:`_clock_went_back`)."""
        self._clock_jump = ""
        self._handed = _ZERO
        """The command last handed to the sender (sent, or about to be): the stream sends a
        change of command at once, and the same command again at ``command_rate``."""
        self._next_send = -math.inf
        self._stopping = False
        self._stream: threading.Thread | None = None
        self._fault: BaseException | None = None
        # the sender (see _sender_loop): the mailbox and the sequence numbers under self._cond
        self._sender: threading.Thread | None = None
        self._mailbox: tuple[float, float] | None = None
        """The command handed over and not taken by the sender yet (one slot: newest wins)."""
        self._handed_seq = 0
        """Counts the commands handed to the sender (those replaced in the mailbox too)."""
        self._settled_seq = 0
        """The ``_handed_seq`` of the newest command the sender has finished sending (or
        failed to): every command handed over up to it is on the wire or replaced."""
        self._on_wire = _ZERO
        """The command the sender last put on the wire (a send that succeeded)."""
        self._sends = 0
        """Sends that succeeded (:attr:`commands_sent`)."""
        # emergency stop and operator status
        self._estop = False
        self._estop_presses = 0
        self._status = BridgeStatus(state="ok")
        self._under_estop = self._status
        """What the status would be without the emergency stop engaged (lock held): what its
        release shows again, if it is a condition that still holds (_RESUMED_AFTER_ESTOP)."""
        self._recovering = False
        # the status thread (see _status_loop): all under self._status_cond, which may be taken
        # with self._cond held (never the other way round); listeners run under neither
        self._status_cond = threading.Condition(threading.Lock())
        self._status_listeners: list[Callable[[BridgeStatus], None]] = []
        self._status_thread: threading.Thread | None = None
        self._status_backlog: deque[BridgeStatus] = deque()
        """The status changes not given to the listeners yet, oldest first."""
        self._status_dropped = 0
        """Changes dropped from a full backlog since the status thread last logged it."""
        self._status_closing = False
        """``close`` is giving the listeners the last changes: the status thread then ends."""
        self._status_ended = False
        """``close`` is done with the listeners: no change is recorded for them any more."""
        self._status_delivering = threading.Lock()
        """Held by the status thread while it calls the listeners, and by
        :meth:`_with_settled_status`: what is published the one way is never out of order with
        what is published the other."""

    @property
    def robot_radius(self) -> float:
        return self._rt.robot_radius

    @property
    def arena(self) -> Arena | None:
        return self._arena

    @property
    def status(self) -> BridgeStatus:
        if self.closed:
            return BridgeStatus(state="closed")
        with self._cond:
            return self._status

    @property
    def commands_sent(self) -> int:
        """Commands put on the wire so far (the stream's and the steps')."""
        return self._sends

    def add_status_listener(self, listener: Callable[[BridgeStatus], None]) -> None:
        """Call ``listener(status)`` on every status change from now on, in the order of the
        changes.

        Listeners are called from the bridge's status thread (``<name>-status``), one call at a
        time, never from the thread that changed the status and never under the lock of the
        bridge's safety rules: a listener may block (publish, log, write) without delaying a
        step, an emergency stop or the lost-odometry stop, only the listeners' calls after it
        (the other listeners' for the same change too). The bridge's :attr:`status` may have
        changed again by the time a listener runs: use its argument. While a listener blocks,
        at most :data:`_STATUS_BACKLOG` (100) changes wait for it (the oldest are dropped,
        logged). ``close`` gives the listeners the changes still pending, waiting up to
        :data:`_STATUS_WAIT` (1 s) for them; none is called after ``close`` returns, unless one
        was still blocked then (it is logged; the changes it has not got are dropped). An
        exception in a listener is logged and ignored."""
        with self._status_cond:
            self._status_listeners.append(listener)

    # -- called by the receive thread ------------------------------------------------------------

    def _odometry_arrived(self, sample: Any, age: float = 0.0) -> None:
        """A new odometry sample, received ``age`` seconds ago (a transport that timestamps
        frames on arrival says how long the sample waited before its receive thread got to it:
        a sample older than a step's command must not pass for that step's result)."""
        with self._cond:
            self._sample = sample
            self._received = self._now() - max(0.0, age)
            self._cond.notify_all()

    def _note_contact(self, touching: bool) -> None:
        with self._cond:
            if touching and not self._touching and self._lease > self._now():
                self._wanted = _ZERO  # a bumper that starts touching drops the command at once
                self._cond.notify_all()
            self._touching = touching
            self._contact_since_step = self._contact_since_step or touching

    def _note_fault(self, problem: str) -> None:
        """The base or its bus reported a fault that needs a person (a drive fault, an exception
        state, bus-off, a lost heartbeat): command zero at once and from then on; the running
        step and every later one raise :class:`~bridges.BridgeError` with ``problem``. Latched
        until the bridge is closed (a new bridge starts afresh). Any thread may call it."""
        with self._cond:
            if self._fault is not None:
                return
            self._fault = BridgeError(problem)
            self._wanted, self._lease = _ZERO, -math.inf
            self._set_status_locked("fault", problem)
            self._cond.notify_all()
        log.error("bridge %s: %s: the base is held still", self.name, problem)

    def _note_estop(self, engaged: bool, why: str = "emergency stop engaged") -> None:
        """The emergency-stop input changed (subclasses call this from their receive thread);
        ``why`` says what engaged it."""
        with self._cond:
            if engaged == self._estop:
                return
            if engaged:
                self._under_estop = self._status
                self._estop = True
                self._estop_presses += 1
                self._wanted, self._lease = _ZERO, -math.inf
                self._set_status_locked("estop", why)
            else:
                self._estop = False
                # what the stop covered and still holds comes back (an operator still needed,
                # odometry lost and not driven since, a recovery going on), not "ok" over it
                under = self._under_estop
                if under.state in _RESUMED_AFTER_ESTOP:
                    self._set_status_locked(under.state, under.detail)
                else:
                    self._set_status_locked("ok")
            self._cond.notify_all()
        if engaged:
            log.warning("bridge %s: %s: the base is held still", self.name, why)
        else:
            log.warning("bridge %s: emergency stop released", self.name)

    # -- the bridge's clock -----------------------------------------------------------------------

    def _now(self) -> float:
        """The bridge's clock, seconds: periods, leases, rates and odometry ages are measured on
        it. Wall-clock monotonic time here; a subclass may follow a simulator's clock instead
        (then it must notify ``self._cond`` whenever that clock advances)."""
        return time.monotonic()

    def _clock_went_back(self, problem: str) -> None:
        """The bridge's clock jumped back (a simulator reset; lock held; the subclass calls
        it from the clock's thread). Every time the bridge keeps (the lease of the command in
        force, the next send, the running step's period, the odometry's arrival) is on the
        old clock and would hold for as long as the jump: the command drops to zero now and
        is sent at once, the odometry counts as not received, and a running step ends with
        :class:`~bridges.FeedbackLostError` saying ``problem``. The next step starts afresh
        on the new clock."""
        self._clock_epoch += 1
        self._clock_jump = problem
        self._wanted, self._lease = _ZERO, -math.inf
        self._next_send = self._step_end = self._received = -math.inf
        self._cond.notify_all()
        log.warning("bridge %s: %s: the base was stopped", self.name, problem)

    def _wait(self, timeout: float) -> None:
        """Wait on ``self._cond`` (lock held) for at most ``timeout`` seconds of :meth:`_now`,
        or until notified. Callers re-check their condition and the clock after it returns."""
        self._cond.wait(timeout)

    def _clock_problem(self) -> str | None:
        """Why :meth:`_now` cannot be trusted right now (a simulator's clock that stopped), or
        ``None``. While it is not ``None`` the base gets zero and steps fail at once instead of
        waiting for time that does not pass (lock held)."""
        return None

    # -- subclass hooks --------------------------------------------------------------------------

    @abstractmethod
    def _send(self, linear: float, angular: float) -> None:
        """Put one velocity command on the wire. Called only from the bridge's sender thread,
        one call at a time, without the stream's lock (it may block, and may raise: a failure
        latches the ``fault`` status and fails the next step)."""

    @abstractmethod
    def _to_state(self, sample: Any, collided: bool) -> RobotState:
        """The state an odometry sample (what the subclass passed to _odometry_arrived) shows."""

    @abstractmethod
    def _source(self) -> tuple[str, str]:
        """Where odometry should come from, and a hint for when it does not (messages)."""

    # -- the command stream ----------------------------------------------------------------------

    def _start_stream(self) -> None:
        """Start re-sending the command in force (zero until a step says otherwise), and the
        sender thread that puts it on the wire."""
        with self._cond:
            if self._stream is not None:
                return
            self._status_thread = threading.Thread(
                target=self._status_loop, name=f"{self.name}-status", daemon=True
            )
            self._sender = threading.Thread(
                target=self._sender_loop, name=f"{self.name}-sender", daemon=True
            )
            self._stream = threading.Thread(
                target=self._stream_loop, name=f"{self.name}-commands", daemon=True
            )
        self._status_thread.start()
        self._sender.start()
        self._stream.start()

    def _effective(self, now: float) -> tuple[float, float]:
        """The command the base should get now (lock held)."""
        if self._stopping or self._estop or self._fault is not None or now > self._lease:
            return _ZERO
        if self._wanted != _ZERO and self._stale_feedback(now) is not None:
            return _ZERO  # driving blind: stop
        return self._wanted

    def _stale_feedback(self, now: float) -> str | None:
        """What feedback is missing or older than ``odom_timeout`` (lock held; ``None``: all
        is fresh): odometry, and whatever else the subclass needs (:meth:`_stale_sensors`)."""
        clock = self._clock_problem()
        if clock is not None:
            return clock
        age = now - self._received
        if age > self._rt.odom_timeout:
            source, hint = self._source()
            seen = "no odometry" if self._sample is None else f"odometry {age:.2f} s old"
            return f"{seen} {source} (odom_timeout={self._rt.odom_timeout} s; {hint})"
        return self._stale_sensors(now)

    def _stale_sensors(self, now: float) -> str | None:
        """Subclass hook: a sensor the observation needs that is missing or stale (lock held)."""
        return None

    def _transmit(self, command: tuple[float, float], now: float) -> int | None:
        """Hand ``command`` to the sender to put on the wire (lock held; it does not wait for
        the send). It replaces a command not sent yet. Returns its sequence number for
        :meth:`_await_sent` (``None``: the bridge is closing and sends nothing more)."""
        if self._stopping:
            return None
        self._next_send = now + 1.0 / self._rt.command_rate
        self._handed = self._mailbox = command
        self._handed_seq += 1
        self._cond.notify_all()
        return self._handed_seq

    def _sender_loop(self) -> None:
        """The sender thread: put each command handed over on the wire, in the order handed,
        outside the lock (a send that blocks holds up nothing but the sends after it). A
        failure is kept for the next step, as the ``fault`` status. It ends once the bridge
        is closing and the last command handed over (close's zero) went out."""
        while True:
            with self._cond:
                while self._mailbox is None and not self._stopping:
                    self._cond.wait()
                if self._mailbox is None:
                    return
                command, seq = self._mailbox, self._handed_seq
                self._mailbox = None
            problem: Exception | None = None
            try:
                self._send(*command)
            except Exception as exc:
                problem = exc
            with self._cond:
                if problem is None:
                    self._on_wire = command
                    self._sends += 1
                elif self._fault is None:
                    log.error("bridge %s: cannot send commands: %s", self.name, problem)
                    self._fault = problem
                    self._set_status_locked("fault", f"cannot send commands: {problem}")
                self._settled_seq = seq
                self._cond.notify_all()  # (a step ends on a fault; halt and close wait)

    def _await_sent(self, seq: int | None, timeout: float, what: str) -> None:
        """Wait (lock not held) up to ``timeout`` wall-clock seconds for the sender to finish
        with command ``seq`` (``what``'s zero) or a newer one; log when it does not in time."""
        if seq is None:
            return
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._settled_seq < seq:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    log.warning(
                        "bridge %s: the zero command of %s is not on the wire after %.2f s "
                        "(sending blocks); it goes out as soon as the transport takes it",
                        self.name,
                        what,
                        timeout,
                    )
                    return
                self._cond.wait(remaining)

    def _stream_loop(self) -> None:
        with self._cond:
            while not self._stopping:
                now = self._now()
                command = self._effective(now)
                due = now >= self._next_send - _EPSILON  # (a simulated clock's rounding)
                resend = due and not self._waiting_for_step(now)
                if command != self._handed or resend:
                    self._transmit(command, now)
                wake = self._next_send  # staleness is checked at least this often
                if self._lease > now:
                    wake = min(wake, self._lease)
                self._wait(max(1e-4, wake - self._now()))

    def _waiting_for_step(self, now: float) -> bool:
        """On a simulated clock in lockstep, a step's command is not re-sent once its period is
        over: the world then waits (at real-time pace) for the next step instead of running
        on with the old command while the robot decides (lock held)."""
        return self._lockstep and self._wanted != _ZERO and now >= self._step_end - _EPSILON

    def _halt(self) -> None:
        """Zero at once; returns once it is on the wire, or after a control period of a send
        that blocks (a step that fails halts: it must not wait for the transport any longer)."""
        with self._cond:
            self._wanted, self._lease = _ZERO, -math.inf
            seq = self._transmit(_ZERO, self._now())
            self._cond.notify_all()
        self._await_sent(seq, self.period, "halt")

    # -- status ----------------------------------------------------------------------------------

    def _set_status(self, state: str, detail: str = "") -> None:
        with self._cond:
            self._set_status_locked(state, detail)

    def _set_status_locked(self, state: str, detail: str = "") -> None:
        """Change the status (lock held) and hand the change to the status thread, which
        calls the listeners without the lock (:meth:`_status_loop`).

        The status shows the gravest condition that holds: a latched fault (it needs a person
        and lasts until close) over everything, then an engaged emergency stop over the rest.
        A change to a lesser state while a graver one holds is not shown; under an emergency
        stop it is kept for the release (:meth:`_note_estop`)."""
        if self._fault is not None and state != "fault":
            return
        if self._estop and state not in ("estop", "fault"):
            self._under_estop = BridgeStatus(state=state, detail=detail)
            return
        new = BridgeStatus(state=state, detail=detail)
        if new == self._status:
            return
        self._status = new
        with self._status_cond:
            if self._status_ended:
                return
            if len(self._status_backlog) >= _STATUS_BACKLOG:
                self._status_backlog.popleft()  # (a listener blocks: keep the newest)
                self._status_dropped += 1
            self._status_backlog.append(new)
            self._status_cond.notify_all()

    def _status_loop(self) -> None:
        """The status thread: give each status change to every listener, in the order of the
        changes, without any of the bridge's locks (a listener that blocks holds up nothing
        but the calls after it). It ends once the bridge is closing and no change is left."""
        while True:
            with self._status_cond:
                while not self._status_backlog and not self._status_closing:
                    self._status_cond.wait()
                if not self._status_backlog:
                    return
                status = self._status_backlog.popleft()
                dropped, self._status_dropped = self._status_dropped, 0
                listeners = tuple(self._status_listeners)
            if dropped:
                log.warning(
                    "bridge %s: a status listener blocked: the %d oldest status change(s) "
                    "waiting for it were dropped (the newest %d kept)",
                    self.name,
                    dropped,
                    _STATUS_BACKLOG,
                )
            with self._status_delivering:
                for listener in listeners:
                    try:
                        listener(status)
                    except Exception:  # an operator display must never stop the robot
                        log.exception("bridge %s: status listener failed", self.name)

    def _with_settled_status(self, publish: Callable[[BridgeStatus], None]) -> bool:
        """Call ``publish(status now)`` if the listeners have had every change (none waits and
        none is being delivered), and return True; else return False at once.

        For a periodic republish of the status (the ``ros2`` bridge's every ``status_period``)
        beside the listeners' change-by-change one: while a listener is behind, the status now
        is newer than changes it has not got yet, and publishing it would show subscribers the
        statuses out of order. The call is serialised with the status thread's deliveries, so a
        change recorded meanwhile is delivered after it."""
        if not self._status_delivering.acquire(blocking=False):
            return False
        try:
            with self._status_cond:
                if self._status_backlog or self._status_ended:
                    return False
                status = self._status  # (no change waits: the listeners have had this one)
            publish(status)
            return True
        finally:
            self._status_delivering.release()

    def _stop_status(self) -> None:
        """Let the status thread give the listeners the changes still pending and end; wait
        up to :data:`_STATUS_WAIT` for it (lock not held), then drop what is left, logged."""
        with self._status_cond:
            self._status_closing = True
            self._status_cond.notify_all()
        thread = self._status_thread
        if thread is None or thread is threading.current_thread():
            return  # (a listener that closes the bridge: its thread goes on once it returns)
        thread.join(timeout=_STATUS_WAIT)
        with self._status_cond:
            self._status_ended = True
            left = len(self._status_backlog)
            self._status_backlog.clear()
        if thread.is_alive():
            log.warning(
                "bridge %s: a status listener still blocks after %.1f s at close; %d status "
                "change(s) it has not got are dropped",
                self.name,
                _STATUS_WAIT,
                left,
            )

    # -- RobotBridge hooks -----------------------------------------------------------------------

    def _step(self, linear: float, angular: float, timeout: float | None) -> RobotState | None:
        self._start_stream()
        with self._cond:
            self._check_drivable()
            self._contact_since_step = self._touching
            presses = self._estop_presses
            epoch = self._clock_epoch
            sent = self._now()
            self._wanted, self._lease = (linear, angular), math.inf
            self._transmit(self._effective(sent), sent)
            self._cond.notify_all()
            try:
                # hold the period; an emergency stop, a send failure or the clock going back
                # ends it at once
                end = self._step_end = sent + self.period
                while (remaining := end - self._now()) > _EPSILON:
                    if self._estop_presses != presses or self._fault is not None:
                        break
                    if self._clock_problem() is not None or self._clock_epoch != epoch:
                        break
                    self._wait(remaining)
                state = self._fresh_locked(after=sent, timeout=self._rt.odom_timeout)
            finally:
                if self._clock_epoch == epoch:
                    self._lease = self._now() + self.period  # then zero, unless a step follows
                self._cond.notify_all()
            if self._clock_epoch != epoch:
                message = f"bridge {self.name!r}: {self._clock_jump}: the base was stopped"
                self._set_status_locked("feedback_lost", message)
                raise FeedbackLostError(message)
            if self._fault is not None:
                raise BridgeError(f"bridge {self.name!r}: {self._fault}") from self._fault
            if self._estop_presses != presses:
                raise EmergencyStopError(
                    f"bridge {self.name!r}: emergency stop engaged during the step", state
                )
        if state is None:
            with self._cond:
                problem = self._stale_feedback(self._now()) or "no odometry after the step"
            message = f"bridge {self.name!r}: {problem}: the base was stopped"
            self._set_status("feedback_lost", message)
            raise FeedbackLostError(message)
        with self._cond:  # (read and changed at once: another thread may change it between)
            if self._status.state == "feedback_lost":
                self._set_status_locked("ok")
        self._check_fence(state)
        return state

    def _check_drivable(self) -> None:
        """Refuse to start a step the base must not drive (lock held)."""
        if self._fault is not None:
            raise BridgeError(f"bridge {self.name!r}: {self._fault}") from self._fault
        if self._estop:
            raise EmergencyStopError(
                f"bridge {self.name!r}: emergency stop engaged", self._latest_locked()
            )
        problem = self._stale_feedback(self._now())
        if self._sample is not None and problem is not None:
            raise FeedbackLostError(
                f"bridge {self.name!r}: {problem}: not driving", self._latest_locked()
            )

    def _check_fence(self, state: RobotState) -> None:
        if not self._rt.max_distance or self._recovering or self._home is None:
            return
        away = math.hypot(state.x - self._home[0], state.y - self._home[1])
        if away > self._rt.max_distance:
            raise GeofenceError(
                f"bridge {self.name!r}: the base is {away:.2f} m from where it started, beyond "
                f"max_distance={self._rt.max_distance} m: stopped",
                state,
            )

    def _latest_locked(self) -> RobotState | None:
        if self._sample is None:
            return None
        return self._to_state(self._sample, self._touching)

    def _read_state(self) -> RobotState:
        self._start_stream()
        with self._cond:
            first = self._sample is None  # the base may still be starting: be patient once
            timeout = self._rt.startup_timeout if first else self._rt.odom_timeout
            state = self._fresh_locked(after=-math.inf, timeout=timeout)
        if state is None:
            with self._cond:
                problem = self._stale_feedback(self._now())
                if first and self._sample is None and self._clock_problem() is None:
                    source, hint = self._source()
                    problem = (
                        f"no odometry {source} within startup_timeout="
                        f"{self._rt.startup_timeout} s ({hint})"
                    )
            raise BridgeTimeoutError(
                f"bridge {self.name!r}: {problem or 'no fresh odometry in time'}"
            )
        return state

    def _fresh_locked(self, *, after: float, timeout: float) -> RobotState | None:
        """The newest odometry received after ``after``, with every feedback fresh, waiting up
        to ``timeout`` for it (lock held)."""
        deadline = self._now() + timeout
        epoch = self._clock_epoch
        while (
            self._sample is None
            or self._received <= after
            or self._stale_feedback(self._now()) is not None
        ):
            remaining = deadline - self._now()
            if remaining <= 0 or self._clock_problem() is not None or self._clock_epoch != epoch:
                return None
            self._wait(remaining)
        state = self._to_state(self._sample, self._contact_since_step)
        if self._home is None:
            self._home = (state.x, state.y)
        return state

    def _close(self) -> None:
        self._start_stream()  # (the sender sends the zero, also for a bridge that never ran)
        with self._cond:
            self._wanted, self._lease = _ZERO, -math.inf
            seq = self._transmit(_ZERO, self._now())  # leave the base stopped
            self._stopping = True
            self._cond.notify_all()
        self._await_sent(seq, _ZERO_WAIT, "close")
        here = threading.current_thread()
        if self._stream is not None and self._stream is not here:
            self._stream.join(timeout=2.0)
        if self._sender is not None and self._sender is not here:
            self._sender.join(timeout=0.5)  # (it is done, unless a send blocks: logged above)
        # the status changes until now reach the listeners before the transport is released
        # (the ros2 bridge's last, STALE status then comes after them)
        self._stop_status()
        self._shutdown()

    @abstractmethod
    def _shutdown(self) -> None:
        """Release the transport (called once, after the last zero command was sent)."""

    # -- recovery --------------------------------------------------------------------------------

    def _recover(self) -> RobotState:
        self._recovering = True
        try:
            state = self._read_state()
            for _ in range(self._rt.recovery_attempts):
                self._await_estop_release()
                problem = self._blocked(state)
                if problem is None:
                    break
                self._set_status("recovering", problem)
                log.warning("bridge %s: %s: recovering before the episode", self.name, problem)
                try:
                    state = self._manoeuvre(state)
                except EmergencyStopError as exc:
                    state = exc.state or self._read_state()
            self._await_estop_release()
            problem = self._blocked(state)
            if problem is not None:
                self._await_operator(problem)
        finally:
            self._recovering = False
            self.halt()
        with self._cond:
            # a fault latched meanwhile (it needs a person) or an e-stop engaged since the
            # last release check keeps its status: an operator must not read "ok" over it
            # (under an e-stop, "ok" is what its release shows: the recovery is over)
            if self._fault is not None:
                raise BridgeError(f"bridge {self.name!r}: {self._fault}") from self._fault
            self._set_status_locked("ok")
            self._contact_since_step = self._touching
        return self._read_state()

    def _blocked(self, state: RobotState) -> str | None:
        """Why an episode must not start from ``state`` (``None``: it may)."""
        with self._cond:
            return self._problem(state, self._touching)

    def _problem(self, state: RobotState, touching: bool) -> str | None:
        if touching or state.collided:
            return "the base touches an obstacle"
        near = self._nearest(state)
        if near is not None:
            distance, angle = near
            return (
                f"an obstacle {distance:.2f} m away at {math.degrees(angle):.0f} deg "
                f"(clear: {self.robot_radius + self._rt.recovery_clearance:.2f} m)"
            )
        if self._rt.max_distance and self._home is not None:
            away = math.hypot(state.x - self._home[0], state.y - self._home[1])
            if away > self._rt.max_distance:
                return (
                    f"the base is {away:.2f} m from its start "
                    f"(max_distance {self._rt.max_distance} m)"
                )
        return None

    def _nearest(self, state: RobotState) -> tuple[float, float] | None:
        """Distance and body-frame direction of the closest range reading that is too close
        for the base to count as clear (``None``: none is, or no ranges)."""
        if not state.ranges:
            return None
        i = min(range(len(state.ranges)), key=state.ranges.__getitem__)
        if state.ranges[i] >= self.robot_radius + self._rt.recovery_clearance:
            return None
        return state.ranges[i], self.range_angles[i]

    def _manoeuvre(self, state: RobotState) -> RobotState:
        """One recovery attempt: back off and turn away from the obstacle, or return inside
        the geofence."""
        bearing = self._obstacle_bearing(state)
        if bearing is not None:
            ahead = abs(bearing) < math.pi / 2
            speed = -self._rt.recovery_speed if ahead else self._rt.recovery_speed
            state = self._drive_distance(state, speed, self._rt.recovery_distance)
            turn = -1.0 if bearing > 0 else 1.0  # turn the obstacle's side away
            return self._turn_by(state, turn * self._rt.recovery_turn)
        if self._home is not None:  # outside the geofence: face home and drive back in
            hx, hy = self._home
            away = math.hypot(state.x - hx, state.y - hy)
            state = self._turn_by(
                state, wrap_angle(math.atan2(hy - state.y, hx - state.x) - state.yaw)
            )
            inside = self._rt.max_distance - min(0.2, 0.1 * self._rt.max_distance)
            return self._drive_distance(state, self._rt.recovery_speed, max(0.0, away - inside))
        return state

    def _obstacle_bearing(self, state: RobotState) -> float | None:
        """Body-frame direction of what blocks the base (``None``: nothing does)."""
        near = self._nearest(state)
        if near is not None:
            return near[1]
        with self._cond:
            touching = self._touching
        return 0.0 if touching or state.collided else None

    def _motion_steps(self, amount: float, rate: float) -> int:
        return max(1, math.ceil(abs(amount) / (abs(rate) * self.period)))

    def _drive_distance(self, state: RobotState, speed: float, distance: float) -> RobotState:
        """Drive straight at ``speed`` until ``distance`` is covered (by odometry). Stops early
        when a range reading in the way comes closer than the clearance (:meth:`_in_the_way`),
        when the bumper hits something new or when the base stalls (less than a tenth of the
        commanded motion over the last three periods); bounded to three times the nominal
        steps. The geofence is not checked while recovering (the drive back into it starts
        outside), so the ranges are what keeps a long drive home off obstacles."""
        x0, y0 = state.x, state.y
        with self._cond:
            was_touching = self._touching
        track = [(state.x, state.y)]
        for _ in range(3 * self._motion_steps(distance, speed)):
            if math.hypot(state.x - x0, state.y - y0) >= distance:
                break
            if self._in_the_way(state, speed) is not None:
                break
            state = self.step(speed, 0.0)
            track.append((state.x, state.y))
            with self._cond:
                if self._touching and not was_touching:
                    break
                was_touching = self._touching
            if len(track) > _STALL_STEPS:
                (ax, ay), (bx, by) = track[-_STALL_STEPS - 1], track[-1]
                if math.hypot(bx - ax, by - ay) < 0.1 * abs(speed) * self.period * _STALL_STEPS:
                    break
        self.halt()
        return state

    def _in_the_way(self, state: RobotState, speed: float) -> float | None:
        """The nearest range reading within 45 degrees of the way the base drives at ``speed``
        (ahead, or behind when reversing) that is closer than ``robot_radius`` plus
        ``recovery_clearance``; ``None``: none is, or no ranges. What it backs away from lies
        the other way and does not count."""
        if not state.ranges:
            return None
        clear = self.robot_radius + self._rt.recovery_clearance
        heading = 0.0 if speed > 0 else math.pi
        near = [
            r
            for r, a in zip(state.ranges, self.range_angles, strict=False)
            if r < clear and abs(wrap_angle(a - heading)) <= math.pi / 4
        ]
        return min(near, default=None)

    def _turn_by(self, state: RobotState, angle: float) -> RobotState:
        """Turn in place by ``angle`` radians (by odometry), bounded like a drive."""
        rate = math.copysign(min(1.0, self.max_angular), angle)
        turned, yaw = 0.0, state.yaw
        for _ in range(3 * self._motion_steps(angle, rate)):
            if abs(turned) >= abs(angle) - 0.02:
                break
            remaining = abs(angle) - abs(turned)
            state = self.step(0.0, math.copysign(min(abs(rate), remaining / self.period), rate))
            turned += wrap_angle(state.yaw - yaw)
            yaw = state.yaw
        self.halt()
        return state

    def _await_estop_release(self) -> None:
        with self._cond:
            engaged = self._estop
        if engaged:
            log.warning("bridge %s: waiting for the emergency stop to be released", self.name)
            self._wait_until(lambda: not self._estop, "the emergency stop to be released")

    def _await_operator(self, problem: str) -> None:
        message = (
            f"cannot get clear after {self._rt.recovery_attempts} attempts ({problem}): the "
            "base is stopped; an operator must move it clear"
        )
        log.error("bridge %s: %s (waiting up to %g s)", self.name, message, self._rt.operator_wait)
        self._set_status("operator_needed", message)

        def clear() -> bool:  # called with the lock held
            state = self._latest_locked()
            return not (
                state is None or self._estop or self._problem(state, self._touching) is not None
            )

        self._wait_until(clear, "an operator to clear the base")
        log.warning("bridge %s: the base is clear again", self.name)

    def _wait_until(self, condition: Callable[[], bool], what: str) -> None:
        """Wait (lock taken here) until ``condition()`` holds, logging every few seconds;
        ``RecoveryError`` after ``operator_wait``."""
        deadline = time.monotonic() + self._rt.operator_wait
        next_log = time.monotonic() + _WAIT_LOG_EVERY
        with self._cond:
            while not condition():
                now = time.monotonic()
                if now >= deadline:
                    raise RecoveryError(
                        f"bridge {self.name!r}: gave up waiting for {what} after "
                        f"{self._rt.operator_wait} s (operator_wait); the base is stopped"
                    )
                if now >= next_log:
                    log.warning("bridge %s: still waiting for %s", self.name, what)
                    next_log = now + _WAIT_LOG_EVERY
                self._cond.wait(min(self.period, deadline - now))
