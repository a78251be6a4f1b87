"""Command acceptance: which received commands may drive the servos.

Pure: :func:`check` takes the command, the receive time on the device clock and the
:class:`AcceptState` (what was learnt from the commands accepted so far), and returns either a
Reject reason or the next AcceptState. Nothing here reads a clock or touches hardware.

Rules, in the order they are checked (the first that fails names the reason):

1. ``WRONG_DEVICE``: ``device_id`` is not this device's.
2. ``NOT_FINITE``: any float field is NaN or ±inf.
3. ``OUT_OF_RANGE``: outside the protocol's physical envelope (|α|, |β| ≤ π, 0 ≤ d ≤ 0.05 m,
   0 < ttl ≤ 10 s, 0 ≤ force_target ≤ 50 N, a known mode, seq a u32). Values inside the envelope
   but beyond the device's own limits are *not* rejected: pi_thimble.limits saturates and flags
   them (never clipped silently).
3a. ``WRONG_EPOCH``: the command does not echo the device's current epoch (a random u32 the
   device draws at start and after every idle spell of ``resync_s``, and publishes in every
   State and Info). So a frame recorded in another session of the device — before a restart
   or before an idle spell — is refused whatever its seq, t_host and ttl, and the first command
   after an idle spell or a restart is judged only against what this epoch has seen.
4. Series (``DUPLICATE``, ``STALE``): commands come in *series*, one per sender run (seq + 1
   per command, t_host the sender's monotonic clock: within a series both grow together). The
   device remembers up to four: the *current* one (of the last accepted command) and up to
   ``OTHERS`` (3) others. Per series it knows the last accepted command's ``seq₀`` and
   ``t₀``, when it arrived (``Δ`` ago), how many it accepted, and its clock offset ``o``
   (rule 5), so ``t_rx − o`` is the latest the sender's clock can read now (to within the
   least delay seen). Against one series, a command

   - *continues* it when its seq is newer (u32 serial-number order, so a wrap is newer) by at
     most ``SEQ_JUMP + SEQ_RATE·Δ`` (100 + 1000/s·Δ) and
     ``t₀ − REORDER_S ≤ t_host ≤ t_rx − o + FUTURE_S`` (1 ms, 5 ms);
   - is ``STALE`` when its seq is newer but ``t_host < t₀ − REORDER_S``, or when it does not
     continue the series and ``t_host ≤ t₀`` (``DUPLICATE`` if its seq is ``seq₀``): every
     replay of a series' commands is one of these;
   - is *later* than it otherwise (``t_host > t₀`` with a seq jump — far ahead, or back: a
     restarted sender — or a t_host ahead of the clock estimate by more than ``FUTURE_S``).

   A command is first judged against the longest series (the one that accepted the most
   commands, of equal ones the older: the series *in control*): it goes into it when it
   continues it, and is rejected when that series calls it STALE or DUPLICATE (a replay of the
   host's own commands). So no other series — one at or near the ahead bound, many interleaved
   ones — can call the next command of the series in control STALE. A command later than the
   series in control is then compared, in most-recently-used order, with the other series
   that can be the host's (*plausible*: more than one command, and a last t_host not more than
   ``AHEAD_S`` (30 ms) ahead of the longest one's clock): the first it continues takes it, the
   first that calls it STALE or DUPLICATE rejects it. A command later than every plausible
   series may continue one of the others (a lone command, a series far ahead); one that is
   STALE or DUPLICATE against such a series is rejected too, unless that series is a lone
   command far ahead (an outlier from the future: ignored); otherwise it is accepted at once
   as a new series (the least
   recently used lone command ahead of the clock, else lone command, else series other than
   the longest is forgotten to make room: the series in control is never pushed out of
   memory). A command equal to any series' last (seq and t_host) is a DUPLICATE.

   Consequences: a lone outlier (seq + 100000, t_host + 1000 s, a seq behind with a later
   t_host) is applied once (:attr:`Accepted.in_control` False: the device keeps the still
   valid command of the series in control and goes back to it when the outlier's ttl ends),
   and the host's next command continues the host's series; a forged
   command that continues the host's series (its next seq, a t_host at most ``FUTURE_S``
   ahead of the host's clock estimate) holds the host's own commands off until their t_host
   passes it (≤ 5 ms plus the delay jitter: one command at 100 Hz); a restarted host on the
   same clock (a new seq, a later t_host) is accepted at once. What this cannot do: tell an
   unauthenticated sender's valid command from the host's (mutual TLS and the access-control
   list do that); accept at once a restarted host whose clock reads earlier than the last
   accepted t_host (it is accepted after ``resync_s``); keep a sender that streams commands of
   its own from interleaving them with the host's (each series is accepted).
5. ``EXPIRED``: the command's age on arrival exceeds its ttl. The device cannot read the host's
   clock: per series it keeps the smallest observed ``t_rx − t_host`` (clock offset plus the
   least transport delay seen; it may creep upward by ``drift_rate`` per second so a slow
   clock drift never expires everything). The measured part of the age, ``t_rx − t_host −
   offset``, is a lower bound of the true age (the least delay is not known, only that it is
   ≥ 0). The age judged against the ttl is that lower bound plus ``MIN_AGE_S`` (1 ms), the
   least age assumed of any command: a command whose ttl is below 1 ms is always EXPIRED, and
   a command at a new least delay (its measured part is 0) is judged by the 1 ms alone. A new
   series starts from the offset of the most recent plausible series (the same clock after a
   restart; a clock that reads later only lowers it); the very first command after start or
   ``resync_s`` has no offset to go by and is judged by the 1 ms alone.

After ``resync_s`` without an accepted command every series is forgotten and the next valid
command is accepted as the first; the device draws a new epoch at that moment, so nothing sent
before the idle spell is accepted after it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pi_thimble.protocol import (
    ANGLE_MAX,
    D_MAX,
    FORCE_TARGET_MAX,
    TTL_MAX,
    Command,
    CommandMode,
    Reject,
)

# The physical envelope is the protocol's (binary32-rounded) range, repeated defensively here
# because a Command object can also be built in-process.
_U32 = 1 << 32
_HALF = _U32 >> 1
_NUMBER = (int, float)
_isfinite = math.isfinite

#: a series may skip this many seq numbers at any moment (lost commands) [-]
SEQ_JUMP = 100
#: …plus this many per second since its last accepted command (a sender at ≤ 1 kHz) [1/s]
SEQ_RATE = 1000.0
#: how far a command's t_host may be ahead of the sender's clock estimate (t_rx − offset) and
#: still continue its series [s] (delay jitter below the least delay seen so far)
FUTURE_S = 0.005
#: a current series this far ahead of another series' clock [s] cannot be that sender's: a
#: command that continues the other series is accepted into it (see rule 4)
AHEAD_S = 0.03
#: a newer seq may carry a t_host this much earlier than the series' last (two threads of
#: one sender taking seq and time in the other order) [s]
REORDER_S = 0.001
#: series remembered besides the current one
OTHERS = 3
#: the least age assumed of any command on arrival [s]
MIN_AGE_S = 1e-3

_FITS, _NEW = 0, 1  # fit outcomes besides a Reject


@dataclass(frozen=True)
class Series:
    """One sender run as acceptance knows it: its last accepted command."""

    seq: int  #: last accepted seq
    t_host: float  #: its host timestamp [s, host clock]
    t_rx: float  #: when it arrived [s, device clock]
    offset: float  #: min observed (t_rx − t_host) of this series [s]
    count: int = 1  #: commands accepted into it


@dataclass(frozen=True)
class AcceptState:
    """What acceptance remembers: the current series and up to ``OTHERS`` others (most
    recently used first)."""

    current: Series | None = None
    others: tuple[Series, ...] = ()

    @property
    def other(self) -> Series | None:
        """The most recently used of the others (None: none)."""
        return self.others[0] if self.others else None

    @property
    def seq(self) -> int | None:
        """Last accepted seq (None: nothing accepted yet)."""
        return None if self.current is None else self.current.seq

    @property
    def t_host(self) -> float:
        return 0.0 if self.current is None else self.current.t_host

    @property
    def t_rx(self) -> float:
        return 0.0 if self.current is None else self.current.t_rx

    @property
    def offset(self) -> float | None:
        return None if self.current is None else self.current.offset


@dataclass(frozen=True)
class Accepted:
    """The command passed; ``state`` is the new acceptance state."""

    state: AcceptState
    age: float  #: age judged against the ttl: measured lower bound + MIN_AGE_S [s]
    new_series: bool = False  #: it started a new series
    #: it went into the series in control (the longest, after this command): False for an
    #: outlier, whose own ttl must not shorten the hold of the controlling series' command
    in_control: bool = True


def seq_newer(seq: int, last: int) -> bool:
    """True when ``seq`` follows ``last`` in u32 serial-number order (RFC 1982)."""
    diff = (seq - last) % _U32
    return 0 < diff < _HALF


def _fit(cmd: Command, t_rx: float, s: Series, drift_rate: float) -> int | Reject:
    """How ``cmd`` relates to series ``s``: _FITS, _NEW, or the Reject (STALE, DUPLICATE)."""
    diff = (cmd.seq - s.seq) % _U32
    t_host = cmd.t_host
    elapsed = t_rx - s.t_rx
    if elapsed < 0.0:
        elapsed = 0.0
    if 0 < diff < _HALF:  # newer
        if t_host < s.t_host - REORDER_S:
            return Reject.STALE  # a sender's seq and clock grow together
        if (diff <= SEQ_JUMP + SEQ_RATE * elapsed
                and t_host <= t_rx - (s.offset + drift_rate * elapsed) + FUTURE_S):
            return _FITS
    if t_host > s.t_host:
        return _NEW  # later than all of this series' commands: another sender run
    return Reject.DUPLICATE if diff == 0 else Reject.STALE


def check(cmd: Command, t_rx: float, device_id: int, state: AcceptState, *,
          epoch: int | None = None, resync_s: float = 1.0, drift_rate: float = 1e-3
          ) -> Reject | Accepted:
    """Accept or reject one command received at ``t_rx`` [s, device monotonic clock].

    ``epoch``: the device's current epoch (None: not checked). Returns a :class:`Reject`
    reason, or :class:`Accepted` with the next state.
    """
    if cmd.device_id != device_id:
        return Reject.WRONG_DEVICE
    for x in (cmd.t_host, cmd.alpha, cmd.beta, cmd.d, cmd.ttl, cmd.force_target):
        if not (isinstance(x, _NUMBER) and _isfinite(x)):
            return Reject.NOT_FINITE
    if not _in_envelope(cmd):
        return Reject.OUT_OF_RANGE
    if epoch is not None and cmd.epoch != epoch:
        return Reject.WRONG_EPOCH

    cur = state.current
    if cur is not None and t_rx - cur.t_rx > resync_s:
        cur = None  # long silence: forget every series (the current one is the latest)
    sample = t_rx - cmd.t_host
    if cur is not None and not state.others and _fit(cmd, t_rx, cur, drift_rate) == _FITS:
        # the steady stream (one series known, the command continues it): the general path
        # below decides the same, for a third of the cost
        return _accept(cmd, t_rx, sample, cur, cur, (), drift_rate)
    others = () if cur is None else tuple(o for o in state.others
                                           if t_rx - o.t_rx <= resync_s)
    known = (cur, *others) if cur is not None else ()  # most recently used first
    into: Series | None = None
    live: list[Series] = []
    if known:
        for k in known:
            if cmd.seq == k.seq and cmd.t_host == k.t_host:
                return Reject.DUPLICATE  # a series' last command again
        # judged against the series that can be the host's: the longest one (of equal ones
        # the older), and every other that is neither a lone command nor far ahead of the
        # longest one's clock
        longest = _longest(known)
        live = [k for k in known
                if k is longest or not _discountable(k, longest, drift_rate)]
        # a command that continues a series goes into it, the longest first: no other
        # series (ahead of its clock, or many interleaved ones) can call it STALE
        v = _fit(cmd, t_rx, longest, drift_rate)
        if v == _FITS:
            into = longest
        elif v != _NEW:
            return v  # type: ignore[return-value]  # a replay of the series in control
        else:  # later than the series in control: the other plausible ones, then the rest
            for k in live:
                if k is longest:
                    continue
                v = _fit(cmd, t_rx, k, drift_rate)
                if v == _FITS:
                    into = k
                    break
                if v != _NEW:
                    return v  # type: ignore[return-value]
            else:  # later than every live series: it may continue a passed-over one
                for k in known:
                    if any(k is x for x in live):
                        continue
                    v = _fit(cmd, t_rx, k, drift_rate)
                    if v == _FITS:
                        into = k
                        break
                    if v != _NEW and (k.count > 1 or not _ahead(k, longest, drift_rate)):
                        return v  # type: ignore[return-value]  # a replay of a plausible one
    if into is not None:
        keep = tuple(k for k in known if k is not into)
    else:
        keep = _evict(known, drift_rate)
    return _accept(cmd, t_rx, sample, into, into if into is not None else (
        live[0] if live else None), keep, drift_rate)


def _accept(cmd: Command, t_rx: float, sample: float, into: Series | None,
            base: Series | None, keep: tuple[Series, ...], drift_rate: float
            ) -> Reject | Accepted:
    """The ttl check, then the new state: ``cmd`` accepted into series ``into`` (None: a new
    series, its offset from ``base``), the other series ``keep``."""
    # The offset estimate may creep upward (slow clock drift) but snaps down to any smaller
    # sample. A new series starts from the most recent plausible one's: right for a restart
    # on the same clock, conservative otherwise (a clock that reads later gives a smaller
    # sample, which wins; one that reads earlier could only make its commands older), and an
    # attacker's own series gains nothing by it.
    if base is None:
        offset = sample
    else:
        offset = min(base.offset + drift_rate * max(0.0, t_rx - base.t_rx), sample)
    age = sample - offset + MIN_AGE_S
    if age > cmd.ttl:
        return Reject.EXPIRED
    new = Series(seq=cmd.seq, t_host=cmd.t_host, t_rx=t_rx, offset=offset,
                 count=1 if into is None else into.count + 1)
    in_control = all(new.count >= k.count for k in keep)
    return Accepted(AcceptState(current=new, others=keep), age, new_series=into is None,
                    in_control=in_control)


def _longest(known: tuple[Series, ...]) -> Series:
    """The series in control: the one that accepted the most commands, of equal ones the
    older (the least recent t_rx)."""
    best = known[0]
    for k in known[1:]:
        if k.count > best.count or (k.count == best.count and k.t_rx < best.t_rx):
            best = k
    return best


def _ahead(s: Series, longest: Series, drift_rate: float) -> bool:
    """Whether series ``s``'s last t_host is more than AHEAD_S ahead of the clock estimate
    of ``longest`` (then it cannot be that sender's)."""
    est = s.t_rx - (longest.offset + drift_rate * abs(s.t_rx - longest.t_rx))
    return s.t_host > est + AHEAD_S


def _discountable(s: Series, longest: Series, drift_rate: float) -> bool:
    """Whether series ``s`` is passed over when a command is judged: it has accepted one
    command only, or it is ahead of the longest series' clock (:func:`_ahead`)."""
    return s.count == 1 or _ahead(s, longest, drift_rate)


def _evict(known: tuple[Series, ...], drift_rate: float) -> tuple[Series, ...]:
    """The ``OTHERS`` series to keep beside a new one (most recently used first). When there
    are more, the one dropped is the least recently used of: the lone commands ahead of the
    longest series' clock, else the lone commands, else every series but the longest (the
    series in control is never forgotten to make room)."""
    if len(known) <= OTHERS:
        return known
    longest = _longest(known)
    singles = [k for k in known if k.count == 1 and k is not longest]
    pool = [k for k in singles if _ahead(k, longest, drift_rate)] or singles or [
        k for k in known if k is not longest]
    drop = min(pool, key=lambda k: k.t_rx)
    return tuple(k for k in known if k is not drop)


def _in_envelope(cmd: Command) -> bool:
    if type(cmd.mode) is CommandMode:  # a decoded command's (no enum lookup)
        mode_ok = True
    else:
        try:
            mode_ok = CommandMode(cmd.mode) in (CommandMode.POSE, CommandMode.FORCE)
        except ValueError:
            mode_ok = False
    return (mode_ok
            and isinstance(cmd.seq, int) and 0 <= cmd.seq < _U32
            and abs(cmd.alpha) <= ANGLE_MAX and abs(cmd.beta) <= ANGLE_MAX
            and 0.0 <= cmd.d <= D_MAX
            and 0.0 < cmd.ttl <= TTL_MAX
            and 0.0 <= cmd.force_target <= FORCE_TARGET_MAX)


def expired_at(cmd: Command, t_rx: float, now: float) -> bool:
    """True when a held command has outlived its ttl on the device clock [s]."""
    return now - t_rx > cmd.ttl
