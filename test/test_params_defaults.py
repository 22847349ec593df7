"""The schema's defaults are the shipped design (issue 15, item 2).

A node started with no params file, or with a file that leaves a value out, runs the stable
1 kHz design of config/eha.yaml; the paper's gains live only in config/paper.yaml, which
therefore writes every value out.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from eha_control import params as P
from eha_control.params.files import _Loader

CONFIG = Path(__file__).resolve().parent.parent / 'config'


def _sections(name: str) -> dict[str, dict[str, Any]]:
    doc = yaml.load((CONFIG / name).read_text(encoding='utf-8'), Loader=_Loader)  # noqa: S506
    return {key: sec['ros__parameters'] for key, sec in doc.items()}


def test_the_defaults_alone_pass_eha_check_at_1_khz() -> None:
    """``eha check`` on the bare defaults: rate 1 kHz, the default deadline, +-20 % plant."""
    from eha_control.analysis.linear import robust_radius

    values = P.defaults()
    assert values['eha_controller']['rate_hz'] == values['eha_sim']['rate_hz'] == 1000.0
    delay = values['eha_sim']['command_delay']
    assert delay == values['eha_controller']['delay_comp']
    res = robust_radius(values, delay, 0.2, 3)
    assert res['stable'], res
    assert res['spectral_radius_worst'] < 1.0


def test_no_params_file_is_the_shipped_design() -> None:
    assert P.load_params(None) == P.defaults() == P.load_params(CONFIG / 'eha.yaml')


def test_every_value_in_eha_yaml_is_its_schema_default() -> None:
    """config/eha.yaml documents the defaults: change one, change the other."""
    wrong = []
    for key, values in _sections('eha.yaml').items():
        nodes = P.NODES if key == '/**' else (key,)
        for name, value in values.items():
            for node in nodes:
                spec = P.SCHEMA[node].get(name)
                if spec is None:
                    continue
                if type(value) is not spec.type or value != spec.default:
                    wrong.append(f'{node}.{name}: eha.yaml {value!r}, default {spec.default!r}')
    assert not wrong, wrong


def test_paper_yaml_states_every_value() -> None:
    """Nothing of the paper design comes from the defaults (which are the 1 kHz design)."""
    sections = _sections('paper.yaml')
    shared = sections.get('/**', {})
    missing = [f'{node}.{name}' for node in P.NODES for name in P.SCHEMA[node]
               if name not in sections.get(node, {}) and name not in shared]
    assert not missing, f'config/paper.yaml leaves these to the defaults: {missing}'
    ctrl = P.load_params(CONFIG / 'paper.yaml')['eha_controller']
    assert (ctrl['design'], ctrl['delay_comp'], ctrl['flow_adapt']) == ('cascade', 0, False)
    assert (ctrl['K1'], ctrl['K2'], ctrl['K3']) == (200.0, 3000.0, 10000.0)


def test_paper_gains_are_not_the_defaults() -> None:
    """The paper's cascade gains need ~50 kHz: they must not be what a bare node runs."""
    assert P.defaults()['eha_controller']['design'] != 'cascade'
