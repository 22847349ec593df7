"""The controller node's decisions (``eha_control.core.controller_loop``), pure: every sample
observed once, a horizon per message, the reference wait/drop rule, the handshake repeat,
and that the node's path gives the offline loop's currents."""

from __future__ import annotations

import numpy as np

from eha_control import params
from eha_control.analysis.offline import simulate
from eha_control.core.baselines import make_controller
from eha_control.core.controller_loop import ControllerLoop
from eha_control.core.reference import PaperSine

MS = 1_000_000


def _values(**sim: object) -> dict:
    v = params.load_params(params.config_path('eha.yaml'))
    v['eha_sim'].update(samples_per_message=5, command_delay=4, **sim)
    v['eha_controller'].update(delay_comp=4, horizon=16)
    return v


def _loop(values: dict, lockstep: bool) -> ControllerLoop:
    ctl = values['eha_controller']
    return ControllerLoop(make_controller(ctl), dt_ns=MS, horizon=ctl['horizon'],
                          lockstep=lockstep, area=params.controller_config(ctl).model.A)


def _refs(j0: int, n: int) -> list:
    ref = PaperSine()
    return [((j0 + i) * MS, ref.sample((j0 + i) * 1e-3)) for i in range(n)]


def test_the_node_path_plans_what_the_offline_loop_plans():
    """Feed the offline run's measured samples to the loop, message by message, with the
    reference on the grid: every planned current is the offline one (bit for bit)."""
    values = _values(noise=True)
    res = simulate(values, 0.3, delay=4)
    loop = _loop(values, lockstep=True)
    loop.reference(_refs(0, 400))
    area = values['eha_sim']['A']
    planned = {}
    for e in range(4, len(res.t), 5):
        samples = [(k * MS, res.y[k, 0], res.y[k, 1], area * res.y[k, 2])
                   for k in range(e - 4, e + 1)]
        (cmd,) = loop.message(samples)
        assert cmd.answered_ns == e * MS and len(cmd.currents) == 16
        assert [r[0] for r in cmd.state_rows] == [s[0] for s in samples]
        planned.update({t // MS: u for t, u in cmd.currents})
    ks = [k for k in range(8, len(res.t))]  # the first command covers 4 + 4 on
    # the sample's current is the newest horizon's: what offline applied
    np.testing.assert_array_equal([planned[k] for k in ks], res.u[ks])


def test_lockstep_waits_for_the_reference_realtime_drops_and_observes():
    values = _values()
    samples = [[(k * MS, 0.0, 0.0, 0.0) for k in range(e - 4, e + 1)] for e in (4, 9, 14)]
    lock = _loop(values, lockstep=True)
    assert lock.message(samples[0]) == [] and len(lock.waiting) == 1
    assert lock.message(samples[1]) == [] and len(lock.waiting) == 2
    got = lock.reference(_refs(0, 40))
    assert [c.answered_ns for c in got] == [4 * MS, 9 * MS] and lock.dropped == 0
    real = _loop(values, lockstep=False)
    assert real.message(samples[0]) == []  # waits: the reference may come
    (dropped,) = real.message(samples[1])  # the next message came first: no command
    assert dropped.currents == [] and len(dropped.state_rows) == 5 and real.dropped == 1
    assert real.ctrl.k == 4  # its samples were observed all the same
    real.reference(_refs(0, 40))
    assert real.ctrl.k == 9 and not real.waiting


def test_a_republished_message_gets_the_same_command_once():
    values = _values()
    loop = _loop(values, lockstep=True)
    loop.reference(_refs(0, 40))
    first = [(k * MS, 0.001, 0.0, 0.0) for k in range(5)]
    (cmd,) = loop.message(first)
    (again,) = loop.message(first)
    assert again.repeat and again.currents == cmd.currents and not again.state_rows
    assert loop.ctrl.k == 4 and loop.samples == 5
