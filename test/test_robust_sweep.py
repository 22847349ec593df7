"""Issue 14: `eha robust --sweep` (one-dimensional grids, vectorised) and `eha check --sweep`,
and ``eha check``'s map over one message period (the monodromy of the periodic loop)."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from eha_control.analysis.linear import closed_loop_jacobian, loop_size, spectral_radius
from eha_control.analysis.loop import LoopTiming, ScalarPlant, run_loop
from eha_control.analysis.offline import simulate
from eha_control.analysis.robust import parse_sweep, sweep
from eha_control.cli import check
from eha_control.cli.robust import main
from eha_control.core.controller import Controller
from eha_control.params import controller_config, load_params, parse_override, reference_from
from eha_sim.config import plant_config
from eha_sim.plant import Plant

CONFIG = Path(__file__).resolve().parent.parent / 'config'


def _timing(p: dict[str, dict[str, Any]], m: int, d: int, h: int) -> dict[str, dict[str, Any]]:
    for item in (f'eha_sim.samples_per_message={m}', f'eha_sim.command_delay={d}',
                 f'eha_controller.delay_comp={d}', f'eha_controller.horizon={h}'):
        parse_override(item, p)
    return p


def test_parse_sweep() -> None:
    name, grid = parse_sweep('alpha=0.7:1.3:0.005')
    assert name == 'alpha' and len(grid) == 121
    assert grid[0] == 0.7 and grid[-1] == 1.3 and grid[60] == 1.0
    assert np.allclose(np.diff(grid), 0.005)
    assert list(parse_sweep('m=0.9:1.0:0.04')[1]) == [0.9, 0.94, 0.98]  # HI off the grid
    for bad in ('alpha', 'alpha=1:2', 'k=0.5:1.5:0.1', 'alpha=1.3:0.7:0.1', 'm=0.7:1.3:0',
                'm=a:b:c', 'gamma=0:1:0.1', 'm=0.5:1:1e-9'):
        with pytest.raises(ValueError, match='--sweep'):
            parse_sweep(bad)


@pytest.mark.parametrize('timing', [(1, 1, 1), (5, 4, 16)])
def test_sweep_points_are_eha_sim_runs(timing: tuple[int, int, int]) -> None:
    """Each point of a grid is offline.simulate with that one factor and the file's seed."""
    p = _timing(load_params(CONFIG / 'eha.yaml'), *timing)
    parse_override('eha_sim.load_case=2', p)
    grids = [parse_sweep('alpha=0.9:1.1:0.1'), parse_sweep('m=0.84:0.84:0.01')]
    out, res = sweep(p, grids, 0.6, timing[1])
    assert [e['param'] for e in out] == ['alpha', 'm'] and len(res.stable) == 4
    for e in out:
        for f, rms in zip(e['factors'], e['rms_e1_m']):
            q = {node: dict(v) for node, v in p.items()}
            q['eha_sim'][e['param']] = p['eha_sim'][e['param']] * f
            ref = simulate(q, 0.6, timing[1]).metrics
            assert rms == pytest.approx(ref['rms_e1_m'], rel=1e-9)
        i = int(np.argmax(e['rms_e1_m']))
        assert e['worst']['factor'] == e['factors'][i]
        assert e['worst']['rms_e1_m'] == max(e['rms_e1_m'])
        assert e['stable_fraction'] == 1.0 and e['seed'] == p['eha_sim']['seed']


def test_main_sweep_json(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(['--params', str(CONFIG / 'eha.yaml'), '--sweep', 'alpha=1.1:1.3:0.05',
               '--sweep', 'm=0.8:0.88:0.04', '--duration', '0.5', '--delay', '2',
               '--set', 'eha_controller.delay_comp=2', '--set', 'eha_sim.samples_per_message=2',
               '--set', 'eha_controller.horizon=8', '--seed', '3', '--json'])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out['stable'] and out['delay'] == 2
    assert out['samples_per_message'] == 2 and out['horizon'] == 8
    assert [s['points'] for s in out['sweeps']] == [5, 3]
    assert all(s['seed'] == 3 for s in out['sweeps'])
    assert out['worst_rms_e1_m'] == max(s['worst']['rms_e1_m'] for s in out['sweeps'])
    rc = main(['--params', str(CONFIG / 'eha.yaml'), '--sweep', 'm=0.9:1.0:0.1',
               '--duration', '0.3'])
    text = capsys.readouterr().out
    assert rc == 0 and 'worst RMS e1' in text and 'm x [0.9, 1]' in text
    assert main(['--sweep', 'x=1:2:1']) == 2
    assert '--sweep' in capsys.readouterr().err


def test_check_sweep_json(capsys: pytest.CaptureFixture[str]) -> None:
    rc = check.main([str(CONFIG / 'eha.yaml'), '--sweep', 'alpha=0.7:1.3:0.3',
                     '--sweep', 'm=0.84:0.84:0.01', '--json'])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out['stable'] and out['spectral_radius_worst'] < 1.0
    assert [s['points'] for s in out['sweeps']] == [3, 1]
    for s in out['sweeps']:
        assert s['loop_worst']['spectral_radius'] <= s['worst']['spectral_radius'] < 1.0
    rc = check.main([str(CONFIG / 'eha.yaml'), '--delay', '4', '--sweep', 'alpha=0.7:0.7:1',
                     '--set', 'eha_sim.samples_per_message=5', '--set',
                     'eha_controller.horizon=16', '--set', 'eha_controller.delay_comp=4'])
    text = capsys.readouterr().out
    assert rc == 0 and '5 samples per message (radius of the 5-sample map)' in text
    with pytest.raises(SystemExit):
        check.main([str(CONFIG / 'eha.yaml'), '--sweep', 'mL=0.9:1.1:0.1'])
    assert check.main([str(CONFIG / 'eha.yaml'), '--set', 'eha_controller.horizon=1']) == 2
    assert 'horizon' in capsys.readouterr().err  # horizon 1 < the file's 5 samples per message


def _unstable(m: int, d: int, h: int) -> dict[str, dict[str, Any]]:
    """The paper's gains at 1 kHz (a loop the check must call unstable), without the
    nonlinearities the linearisation leaves out: no load, observer, noise, end stops or
    current limit."""
    p = _timing(load_params(CONFIG / 'paper.yaml'), m, d, h)
    for item in ('eha_sim.noise=false', 'eha_reference.profile=constant', 'eha_sim.mL=0.0',
                 'eha_controller.observer=false', 'eha_sim.i_max=1000.0',
                 'eha_controller.i_max=1000.0', 'eha_sim.stroke=100.0'):
        parse_override(item, p)
    return p


@pytest.mark.parametrize('timing', [(1, 1, 1), (2, 1, 2), (3, 2, 6)])
def test_the_radius_is_the_growth_per_message(timing: tuple[int, int, int]) -> None:
    """The M-sample map is the loop's monodromy: from a tiny pressure offset the simulated
    loop (run_loop, the very code) grows by the radius per message once the dominant mode has
    taken over (the slope of the log of the envelope, 4-message windows, over the last two
    thirds of the run, until ~1e3 Pa)."""
    m, d, h = timing
    p = _unstable(m, d, h)
    radius = spectral_radius(closed_loop_jacobian(p, d))
    assert radius > 1.4
    pc = replace(plant_config(p['eha_sim']), x0=(0.0, 0.0, 1e-12))
    cc = controller_config(p['eha_controller'])
    plant = Plant(pc)
    x3: list[float] = []
    k = int(math.log(1e15) / math.log(radius))  # messages
    run_loop(ScalarPlant(plant), Controller(cc), reference_from(p['eha_reference']),
             LoopTiming.from_params(p, d), k * m, (pc.params.A, cc.model.A),
             lambda *_: x3.append(plant.x[2]))
    z = np.abs(np.array(x3))
    env = [np.max(z[j * m:(j + 4) * m]) for j in range(k // 3, k - 4)]
    growth = math.exp(np.polyfit(np.arange(len(env)), np.log(env), 1)[0])
    assert growth == pytest.approx(radius, rel=0.03), (growth, radius)


def test_one_sample_messages_are_the_one_sample_map() -> None:
    """M = 1: the state is plant, the delay line, the controller's plan memory (the command
    over the last interval included) and the filter; every eigenvalue is that of the map the
    check used before horizons (the same radius)."""
    p = _timing(load_params(CONFIG / 'eha.yaml'), 1, 1, 1)  # the file's default is 5, 4, 16
    jac = closed_loop_jacobian(p, 1)
    n_est = len(Controller(controller_config(p['eha_controller'])).estimator_state)
    assert jac.shape[0] == loop_size(p, 1) + n_est == 3 + 1 + 2 + 1 + 11
    assert spectral_radius(jac) == pytest.approx(1.0 - 0.1e-3, abs=1e-7)  # the leak
    # per sample the loop alone: beta's damping of the mode (0.99893) at every timing
    for m, d, h in ((1, 1, 1), (2, 2, 8), (5, 4, 16)):
        q = _timing(load_params(CONFIG / 'eha.yaml'), m, d, h)
        n = loop_size(q, d)
        r = spectral_radius(closed_loop_jacobian(q, d)[:n, :n])
        assert r ** (1.0 / m) == pytest.approx(math.exp(-q['eha_controller']['beta'] / 2e3),
                                               abs=2e-5)
