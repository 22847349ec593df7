"""The plant node's bookkeeping (``eha_sim.plant_loop``), pure: messages of samples, command
admission by sequence (never by another host's clock), round trip, lockstep readiness."""

from __future__ import annotations

import pytest

from eha_sim.driver import Reading
from eha_sim.plant_loop import PlantLoop, PlantTiming

MS = 1_000_000


def _loop(**kw: int) -> PlantLoop:
    return PlantLoop(PlantTiming(MS, **{'batch': 5, 'delay': 4, 'n_samples': 23, **kw}),
                     epoch_ns=1_000 * MS)


def test_messages_of_samples_and_the_partial_last_one():
    loop = _loop()
    got = []
    for k in range(23):
        rows = loop.add(Reading(k, 0.0, 0.0, 0.0))
        if rows is not None:
            got.append([r.k for r in rows])
            loop.published_message(rows, k * MS)
    assert got == [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9], [10, 11, 12, 13, 14],
                   [15, 16, 17, 18, 19], [20, 21, 22]]
    assert loop.done and loop.samples_published == 23 and loop.messages == 5
    assert loop.stamp(3) == 1_003 * MS and loop.due(7 * MS + 400_000, MS // 2) == 7
    assert loop.due(10**12) == 22  # capped at the run's last sample


def test_commands_are_judged_by_sequence_and_grid():
    loop = _loop(max_age=10)
    for k in range(15):
        rows = loop.add(Reading(k, 0.0, 0.0, 0.0))
        if rows is not None:
            loop.published_message(rows, 100 * MS + k * MS)  # monotonic publish times
    st = loop.stamp
    pts = [(st(8 + i), 0.01 * i) for i in range(12)]
    h = loop.admit(st(4), pts, 100 * MS + 6 * MS)
    assert (h.answered, h.first, len(h.currents)) == (4, 8, 12)
    assert loop.rtt.n == 1 and loop.rtt.max_ns == 2 * MS  # 106 ms - published at 104 ms
    assert loop.admit(st(4), pts, 0) == 'duplicate'
    assert loop.admit(st(19), pts, 0) == 'future'  # sample 19 is not published yet
    assert loop.admit(st(9) + 1, pts, 0) == 'off_grid'
    assert loop.admit(st(9), [(st(13), 0.1), (st(15), 0.1)], 0) == 'malformed'  # a gap
    assert loop.admit(st(9), [(st(9), 0.1)], 0) == 'malformed'  # for a sample it answers
    late = loop.admit(st(9), [(st(13) + i * MS, 0.1) for i in range(12)], 0,
                      now_sample_ns=st(14))
    assert late.first == 13 and loop.late_commands == 1
    old = _loop(max_age=10)
    for k in range(20):
        rows = old.add(Reading(k, 0.0, 0.0, 0.0))
        if rows is not None:
            old.published_message(rows, k * MS)
    assert old.admit(old.stamp(4), pts, 0) == 'stale'  # 15 samples behind the newest


def test_lockstep_integrates_a_sample_once_its_command_is_in():
    loop = _loop()
    # the handshake: the first message (samples 0-4), nothing after it before a command
    assert all(loop.ready(k) for k in range(5)) and not loop.ready(5)
    loop.published = 4
    loop.admit(loop.stamp(4), [(loop.stamp(8 + i), 0.0) for i in range(12)], 0)
    assert all(loop.ready(k) for k in range(13)) and not loop.ready(13)  # nothing else due
    loop = _loop()
    loop.published = 4
    loop.newest_answered = 0  # (as after a first command: 5-7 are due for no command)
    assert all(loop.ready(k) for k in range(8))  # nothing due before 4 + 4
    assert not loop.ready(8)
    loop.admit(loop.stamp(4), [(loop.stamp(8 + i), 0.0) for i in range(12)], 0)
    assert loop.ready(12) and not loop.ready(13)  # 13 needs the answer to 5..9


def test_summary_has_the_figures_the_run_reports():
    s = _loop().summary()
    for key in ('samples_planned', 'samples_published', 'rtt_p50_s', 'rtt_p99_s',
                'late_commands', 'commands_received', 'rate_hz'):
        assert key in s
    with pytest.raises(TypeError):
        PlantTiming()  # the sample period is not optional


# -- one commander at a time ---------------------------------------------------------------

def _published(loop: PlantLoop, n: int) -> PlantLoop:
    for k in range(n):
        rows = loop.add(Reading(k, 0.0, 0.0, 0.0))
        if rows is not None:
            loop.published_message(rows, k * MS)
    return loop


def _cmd(loop: PlantLoop, answered: int, rx_ns: int, session: str):
    st = loop.stamp
    pts = [(st(answered + 4 + i), 0.01) for i in range(8)]
    return loop.admit(st(answered), pts, rx_ns, session=session)


def test_one_session_holds_the_plant_until_it_is_silent_for_the_timeout():
    loop = _published(_loop(n_samples=0, max_age=50, session_timeout_ns=10 * MS), 40)
    assert loop.session is None and loop.session_changes == 0
    assert _cmd(loop, 4, 100 * MS, 'ctrl-a').answered == 4  # the first session takes it
    assert loop.session == 'ctrl-a' and loop.last_change == (None, 'ctrl-a', 0)
    # another session is refused while the holder speaks, however good its command is
    assert _cmd(loop, 9, 105 * MS, 'ctrl-b') == 'foreign_session'
    assert _cmd(loop, 9, 110 * MS, 'ctrl-b') == 'foreign_session'  # 10 ms: not yet silent
    assert loop.newest_answered == 4 and loop.commands == 1
    # a refused command of the holder still shows it is alive: no take-over 10 ms later
    assert _cmd(loop, 4, 108 * MS, 'ctrl-a') == 'duplicate'
    assert _cmd(loop, 14, 117 * MS, 'ctrl-b') == 'foreign_session'
    assert _cmd(loop, 9, 112 * MS, 'ctrl-a').answered == 9
    # silent for more than the timeout: the next admissible command of another session
    # takes the plant (a refused one does not)
    assert _cmd(loop, 9, 130 * MS, 'ctrl-b') == 'duplicate'  # answers what was answered
    assert loop.session == 'ctrl-a'
    h = _cmd(loop, 14, 131 * MS, 'ctrl-b')
    assert h.answered == 14 and loop.session == 'ctrl-b' and loop.session_changes == 2
    assert loop.last_change == ('ctrl-a', 'ctrl-b', 19 * MS)
    # ... and now the old holder is the foreign one
    assert _cmd(loop, 19, 132 * MS, 'ctrl-a') == 'foreign_session'
    s = loop.summary()
    assert s['commander_session'] == 'ctrl-b' and s['commander_changes'] == 2


def test_an_empty_session_is_the_anonymous_one():
    """frame_id '' is one session: every publisher without a session id shares it."""
    loop = _published(_loop(n_samples=0, max_age=50), 40)
    assert _cmd(loop, 4, 100 * MS, '').answered == 4
    assert loop.session == ''
    assert _cmd(loop, 9, 101 * MS, '').answered == 9  # (another anonymous publisher alike)
    assert _cmd(loop, 14, 102 * MS, 'ctrl-a') == 'foreign_session'
    assert loop.admit(loop.stamp(14), [(loop.stamp(18), 0.0)], 103 * MS).answered == 14
