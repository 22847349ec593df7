"""Fuzz over params files (issue 15, item 4): generated mutants of config/eha.yaml, not a list.

A seeded generator of our own (no hypothesis: the oracle below is what matters, and a plain
``random.Random`` keeps the fast tier free of a dependency) makes >= 2000 mutants:

* values of every type (float, int, bool, string, null, list, mapping, date, binary, huge
  integers), in range, out of range, at open bounds, non-finite (``.inf``, ``.nan``,
  ``1e400``), and tokens that are not YAML;
* keys renamed (typos, another node's key, a node-local key, ``use_sim_time``), deleted,
  added, duplicated; sections renamed (typos, namespaces, wildcards, the other package
  nodes), deleted;
* text damage (a character inserted or deleted, a line re- or dedented, swapped or
  duplicated, control bytes, invalid UTF-8, NUL) and truncation at every tenth byte;
* a quarter of the structured mutants start from config/paper.yaml, whose values are not the
  defaults, so that a key left out must visibly come back as the schema default.

Every mutant is classified; only two outcomes are allowed, and which one is predicted by a
model written here independently of ``load_params`` (its own, pure-Python YAML reading for
the damaged texts, its own range predicate):

* ``accepted``: ``load_params`` returns exactly what the file says (same types), and the
  schema default for everything the file leaves out;
* ``refused``: ``ParamError``, one line, naming the file and the offending key, section or
  line, for the mutants the model refuses.

Any other exception, a wrong value, an acceptance the model refuses (or the reverse), or a
message that names neither the file nor the key fails the test.  The real ``eha sim
--duration 0.05`` and ``eha check --points 2`` mains then run in-process on a seeded subset
of 30 mutants: a refused file exits 2 with the loader's line, an accepted one runs the loop
it describes (the JSON carries the loaded rate, case, seed, noise, observer, delay).
``pytest -s`` prints the counts by outcome and the time.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import random
import re
import time
from collections import Counter
from dataclasses import dataclass, field
from fnmatch import fnmatchcase
from pathlib import Path
from typing import Any

import yaml

from eha_control import params as P
from eha_control.params.schema import (PACKAGE_NODES, ROS_STANDARD, SECTION_OF, closest,
                                       node_local_spec)

CONFIG = Path(__file__).resolve().parent.parent / 'config'
SEED = 20150415
N_STRUCTURED = 1500
N_DAMAGE = 300
N_COMMANDS = 30

# ------------------------------------------------------------------ the oracle's YAML reading


class _OracleDuplicate(Exception):
    def __init__(self, line: int) -> None:
        super().__init__(line)
        self.line = line


class _OracleLoader(yaml.SafeLoader):
    """Pure-Python PyYAML (load_params uses libyaml), floats as YAML 1.2 / rcl, duplicate
    keys refused: an independent reading of what a params file says."""

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        if isinstance(node, yaml.MappingNode):
            seen = set()
            for key_node, _ in node.value:
                if key_node.tag == 'tag:yaml.org,2002:merge':
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    ident = (type(key), key)
                    dup = ident in seen
                except TypeError:
                    continue  # unhashable: the constructor below refuses it
                if dup:
                    raise _OracleDuplicate(key_node.start_mark.line + 1)
                seen.add(ident)
        return super().construct_mapping(node, deep=deep)


_OracleLoader.add_implicit_resolver(
    'tag:yaml.org,2002:float',
    re.compile(r'''^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+][0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$''', re.X),
    list('-+0123456789.'),
)

_BAD = object()  #: a token that is not YAML


def _token_cache() -> dict[str, Any]:
    return {}


_TOKENS: dict[str, Any] = _token_cache()


def token_value(tok: str) -> Any:
    """What YAML makes of ``key: tok`` (``_BAD`` if it is not YAML)."""
    if tok not in _TOKENS:
        try:
            _TOKENS[tok] = yaml.load(f'v: {tok}\n', Loader=_OracleLoader)['v']  # noqa: S506
        except Exception:  # noqa: BLE001 - any YAML failure
            _TOKENS[tok] = _BAD
    return _TOKENS[tok]


def key_value(name: str) -> Any:
    """What YAML makes of a mapping key written ``name`` (``_BAD`` if not YAML)."""
    tag = f'k:{name}'
    if tag not in _TOKENS:
        try:
            doc = yaml.load(f'{name}: 0\n', Loader=_OracleLoader)  # noqa: S506
            _TOKENS[tag] = next(iter(doc)) if isinstance(doc, dict) and len(doc) == 1 else _BAD
        except Exception:  # noqa: BLE001
            _TOKENS[tag] = _BAD
    return _TOKENS[tag]


# ------------------------------------------------------------------------------- the model


@dataclass
class Verdict:
    accepted: bool
    values: dict[str, dict[str, Any]] | None = None
    #: the message must name the file and one of these (key, section or 'line N' ...)
    names: set[str] = field(default_factory=set)
    kind: str = ''  #: refused: key | section | line | file


def _refuse(kind: str, *names: str) -> Verdict:
    return Verdict(False, names=set(names), kind=kind)


def valid(spec: P.Spec, v: Any) -> bool:
    """The schema's rule for one value, stated again: type, choices, range, odd."""
    want = spec.type
    if type(v) is not want:  # bool is no int, int is no float
        return False
    if spec.choices:
        return v in spec.choices
    if want is str:
        return v != '' or spec.default == ''
    if want is bool:
        return True
    if want is float and not math.isfinite(v):
        return False
    if v < spec.lo or v > spec.hi or (spec.lo_open and v <= spec.lo):
        return False
    return not (spec.odd and v % 2 != 1)


def _schema_of(node: str) -> dict[str, P.Spec] | None:
    return P.SCHEMA.get(SECTION_OF.get(node, node))


def model(doc: Any) -> Verdict:
    """What ``load_params`` must do with the (independently read) document ``doc``."""
    if doc is None or doc == {}:
        return _refuse('file')
    if not isinstance(doc, dict):
        return _refuse('file')
    sections: list[tuple[str, dict[Any, Any]]] = []
    problems: list[Verdict] = []

    def walk(mapping: dict[Any, Any], prefix: str) -> None:
        for key, sec in mapping.items():
            where = f'{prefix}{key}'
            if not isinstance(sec, dict) or not sec:
                problems.append(_refuse('section', where))
                continue
            if 'ros__parameters' in sec:
                if len(sec) > 1:
                    problems.append(_refuse('section', where))
                    continue
                values = sec['ros__parameters']
                values = {} if values is None else values
                if not isinstance(values, dict):
                    problems.append(_refuse('section', where))
                    continue
                sections.append((where, values))
                continue
            last = where.rstrip('/').rsplit('/', 1)[-1]
            near = closest('ros__parameters', [k for k in sec if isinstance(k, str)])
            if near is not None or last in PACKAGE_NODES:
                problems.append(_refuse('section', where))
                continue
            walk(sec, where + '/')

    walk(doc, '')
    if problems:
        return problems[0] if len(problems) == 1 else _refuse(
            'section', *set().union(*(p.names for p in problems)))
    out = P.defaults()
    bad: list[str] = []
    shared: list[tuple[str, list[str], dict[Any, Any]]] = []
    own: list[tuple[str, dict[Any, Any]]] = []
    for key, values in sections:
        last = key.rstrip('/').rsplit('/', 1)[-1]
        if '*' in last and [n for n in PACKAGE_NODES if fnmatchcase(n, last)]:
            shared.append((key, [n for n in PACKAGE_NODES if fnmatchcase(n, last)], values))
        elif last in PACKAGE_NODES:
            own.append((last, values))
        else:
            return _refuse('section', last)
    for key, users, values in shared:
        takers_all = [n for n in users if _schema_of(n) is not None]
        for name, v in values.items():
            if name in ROS_STANDARD:
                if type(v) is not bool:
                    bad.append(f'{key}.{name}')
                continue
            takers = [n for n in takers_all if name in _schema_of(n)]
            if not takers and takers_all:
                bad.append(f'{key}.{name}')
            for n in takers:
                if not valid(_schema_of(n)[name], v):
                    bad.append(f'{n}.{name}')
                elif n in out:
                    out[n][name] = v
    for node, values in own:
        schema = _schema_of(node) or {}  # eha_recorder: its node-local parameters only
        for name, v in values.items():
            spec = schema.get(name) or node_local_spec(node, name)
            if name in ROS_STANDARD:
                ok = type(v) is bool
            else:
                ok = spec is not None and valid(spec, v)
            if not ok:
                bad.append(f'{node}.{name}')
            elif name in schema and node in out:
                out[node][name] = v
    if bad:
        return _refuse('key', *bad)
    return Verdict(True, values=out)


def model_of_text(data: bytes) -> Verdict:
    """The model for a damaged file: read it (independently), then ``model``."""
    if b'\0' in data:
        return _refuse('file')
    try:
        text = data.decode('utf-8')
    except UnicodeDecodeError:
        return _refuse('file')
    try:
        doc = yaml.load(text, Loader=_OracleLoader)  # noqa: S506
    except _OracleDuplicate:
        return _refuse('line', 'duplicate key')
    except yaml.YAMLError:
        doc = _tab_inside_plain_scalars(text)
        if doc is None:
            return _refuse('line', 'line ', 'offset')
    return model(doc)


def _tab_inside_plain_scalars(text: str) -> Any:
    """libyaml (load_params, and rcl) reads a tab between two characters of a plain scalar
    as part of it (``600<TAB>.0`` is the string '600\t.0'); pure PyYAML refuses the file.
    The same document read with such tabs taken into the scalar, or None."""
    mark = '\ue000'
    if '\t' not in text or mark in text:
        return None
    try:
        doc = yaml.load(re.sub(r'(?<=[^\s:#])\t(?=[^\s#])', mark, text),  # noqa: S506
                        Loader=_OracleLoader)
    except (yaml.YAMLError, _OracleDuplicate):
        return None

    def back(v: Any) -> Any:
        if isinstance(v, dict):
            return {back(k): back(x) for k, x in v.items()}
        if isinstance(v, list):
            return [back(x) for x in v]
        return v.replace(mark, '\t') if isinstance(v, str) else v

    return back(doc)


# --------------------------------------------------------------------------- the mutants


@dataclass
class Line:
    kind: str  #: comment | section | header | param | raw
    text: str = ''  #: comment/raw: the line; section: its key; param: its key
    tok: str = ''  #: param: the value token
    comment: str = ''

    def render(self) -> str:
        if self.kind == 'section':
            return f'{self.text}:'
        if self.kind == 'header':
            return '  ros__parameters:'
        if self.kind == 'param':
            return f'    {self.text}:{" " + self.tok if self.tok else ""}{self.comment}'
        return self.text


_PARAM = re.compile(r'^    ([^\s:#]+): (\S+)(\s+#.*)?$')


def parse_lines(text: str) -> list[Line]:
    out = []
    for raw in text.splitlines():
        if m := _PARAM.match(raw):
            out.append(Line('param', m[1], m[2], m[3] or ''))
        elif re.match(r'^[^\s#][^#]*:\s*$', raw):
            out.append(Line('section', raw.rstrip().rstrip(':')))
        elif raw.strip() == 'ros__parameters:':
            out.append(Line('header'))
        else:
            out.append(Line('raw', raw))
    return out


def render(lines: list[Line]) -> str:
    return '\n'.join(ln.render() for ln in lines) + '\n'


def structured_model(lines: list[Line]) -> Verdict:
    """``model`` of a file made of well-formed lines, reading only its tokens.

    As in any YAML reading, the whole text is parsed before keys are compared: a token that
    is not YAML is reported before a duplicate key."""
    doc: dict[Any, Any] = {}
    current: dict[Any, Any] | None = None
    duplicate = syntax = False
    for ln in lines:
        if ln.kind == 'section':
            key = key_value(ln.text)
            syntax |= key is _BAD
            duplicate |= key in doc
            doc[key] = {'ros__parameters': None}
            current = None
        elif ln.kind == 'header':
            sec = doc[next(reversed(doc))]
            current = sec['ros__parameters'] = {}
        elif ln.kind == 'param':
            key, v = key_value(ln.text), token_value(ln.tok) if ln.tok else None
            syntax |= key is _BAD or v is _BAD or current is None
            if current is not None:
                duplicate |= key in current
                current[key] = v
    if syntax:
        return _refuse('line', 'line ', 'offset')
    if duplicate:
        return _refuse('line', 'duplicate key')
    return model(doc)


def _spec_of(lines: list[Line], i: int) -> tuple[str, P.Spec | None]:
    """(section, spec) of the param line ``i`` (the /** section: eha_sim's spec)."""
    sec = next(ln.text for ln in reversed(lines[:i]) if ln.kind == 'section')
    node = 'eha_sim' if sec == '/**' else sec
    return sec, P.SCHEMA.get(node, {}).get(lines[i].text)


def _fmt(x: float) -> str:
    text = repr(float(x))
    return text if any(c in text for c in '.en') else text + '.0'


def value_token(rng: random.Random, spec: P.Spec | None) -> tuple[str, str]:
    """(category, token) for a value of ``spec``'s parameter."""
    cat = rng.choice(['valid', 'valid', 'type', 'type', 'range', 'nonfinite', 'other'])
    t = spec.type if spec is not None else float
    if cat == 'valid' and spec is not None:
        if spec.choices:
            return cat, rng.choice([str(c) for c in spec.choices])
        if t is bool:
            return cat, rng.choice(['true', 'false', 'True', 'FALSE', 'on', 'off', 'yes'])
        if t is str:
            return cat, rng.choice(['eha_joint', 'joint_1', "'quoted name'", 'x'])
        lo = spec.lo if math.isfinite(spec.lo) else -1e6
        hi = spec.hi if math.isfinite(spec.hi) else 1e6
        if t is int:
            lo_i, hi_i = int(max(lo, -1000)), int(min(hi, 1000))
            v = rng.randint(lo_i, hi_i)
            if spec.odd and v % 2 == 0:
                v = v + 1 if v + 1 <= hi_i else v - 1
            return cat, str(v)
        base = spec.default if spec.default else 1.0
        v = abs(base) * 10 ** rng.uniform(-2, 2) * rng.choice([1, -1] if lo < 0 else [1])
        v = min(max(v, lo), hi)
        if spec.lo_open and v <= spec.lo:
            v = spec.lo + (hi - spec.lo) * 0.5
        return cat, rng.choice([_fmt(v), f'{v:.6e}', f'{v:.3E}'])
    if cat in ('valid', 'type'):
        return 'type', rng.choice([
            '3000', '-7', '1.0', '0.0', 'true', 'false', 'abc', "'1.0'", '"20.0"', '~', '',
            'null', '[1.0, 2.0]', '[]', '{a: 1}', '{}', '2001-12-14', '!!binary aGVsbG8=',
            '0x1F', '1_000.0', '1' + '0' * 30, '-' + '9' * 25, "''", 'discrete', 'on',
            '12:30:00', '!!str 1.0', '!!float 3', '!!int 5',
        ])
    if cat == 'range' and spec is not None and t in (int, float):
        cands = []
        if math.isfinite(spec.hi):
            cands += [spec.hi * 10 + 1, spec.hi + (1 if t is int else spec.hi * 1e-9 + 1e-12)]
        if math.isfinite(spec.lo):
            cands += [spec.lo - 1, spec.lo - abs(spec.lo) * 1e-9 - 1e-12]
            if spec.lo_open:
                cands += [spec.lo]
        if spec.odd:
            cands += [2, 4]
        cands = cands or [-1e300]
        v = rng.choice(cands)
        return cat, str(int(v)) if t is int else _fmt(v)
    if cat == 'nonfinite':
        return cat, rng.choice(['.inf', '-.inf', '.nan', '.NaN', '+.inf', '1e400', '-1e400',
                                '1e-400', '-0.0'])
    return 'other', rng.choice(['@x', '`x`', '[1.0', '{a', '"open', '%x', '&a 1.0',
                                '!!python/object:os.system ls', 'a: b', '- 1', "'", '|'])


_NEW_KEYS = ['command_timeout', 'realtime_priority', 'summary_file', 'use_sim_time',
             'start_type_description_service', 'state_timeout', 'publish_every', 'device_port',
             'controller', 'dob_bandwidth', 'K1', 'mL', 'profile', 'preview', 'rate_hz',
             'qos_overrides', 'Pss', 'k1', 'ros__parameters', 'output_dir']

_SECTIONS = ['eha_controler', 'eha_contoller', 'Eha_sim', 'eha-sim', 'eha_sim ', 'eha_reference2',
             'eha_refrence', '/eha_sim', '/ns/eha_sim', 'ns/eha_controller', '/**/eha_reference',
             '/**', '/*', '**', 'eha_*', '/ns/eha_s*', 'eha_driver', 'eha_recorder',
             'eha_controller', 'eha_sim', 'eha_reference', 'robot_state_publisher', '/ns/**',
             'eha_joint', '"eha_sim"', "'/**'", '/ns/', 'ros__parameters', '5', 'null', 'true',
             'eha_sim/ros__parameters', 'controller_manager', '/eha_driver', 'eha_recorderr']


def _typo(rng: random.Random, name: str) -> str:
    if len(name) < 2:
        return name + 'x'
    i = rng.randrange(len(name))
    op = rng.randrange(5)
    if op == 0:
        return name[:i] + name[i + 1:]
    if op == 1:
        return name[:i] + name[i] + name[i:]
    if op == 2 and i + 1 < len(name):
        return name[:i] + name[i + 1] + name[i] + name[i + 2:]
    if op == 3:
        return name.swapcase() if name.swapcase() != name else name + '_'
    return name[:i] + rng.choice('abcxyz_0') + name[i + 1:]


def mutate(rng: random.Random, lines: list[Line]) -> tuple[list[Line], str]:
    """One structural mutation of ``lines`` (a copy) and its label."""
    lines = [Line(ln.kind, ln.text, ln.tok, ln.comment) for ln in lines]
    params = [i for i, ln in enumerate(lines) if ln.kind == 'param']
    secs = [i for i, ln in enumerate(lines) if ln.kind == 'section']
    op = rng.choices(['value', 'rename_key', 'delete_key', 'add_key', 'dup_key',
                      'rename_section', 'delete_section'], [10, 3, 2, 2, 1, 2, 1])[0]
    if op == 'value' and params:
        i = rng.choice(params)
        cat, tok = value_token(rng, _spec_of(lines, i)[1])
        lines[i].tok = tok
        return lines, f'value:{cat}'
    if op == 'rename_key' and params:
        i = rng.choice(params)
        sec, _ = _spec_of(lines, i)
        other = rng.choice([n for n in P.SCHEMA['eha_controller']] + _NEW_KEYS)
        lines[i].text = rng.choice([_typo(rng, lines[i].text), other])
        return lines, 'rename_key'
    if op == 'delete_key' and params:
        del lines[rng.choice(params)]
        return lines, 'delete_key'
    if op == 'add_key' and secs:
        i = rng.choice(secs) + 1
        if i < len(lines) and lines[i].kind == 'header':
            key = rng.choice(_NEW_KEYS + [_typo(rng, rng.choice(_NEW_KEYS))])
            spec = P.SCHEMA['eha_sim'].get(key) or node_local_spec('eha_sim', key)
            if key in ROS_STANDARD:
                spec = P.Spec(bool, False, '')
            tok = value_token(rng, spec)[1] if rng.random() < 0.7 else (
                repr(spec.default).lower() if spec is not None and spec.type is bool else
                _fmt(spec.default) if spec is not None and spec.type is float else
                str(spec.default) if spec is not None and spec.type is int else 'x')
            lines.insert(i + 1, Line('param', key, tok))
        return lines, 'add_key'
    if op == 'dup_key' and params:
        i = rng.choice(params)
        lines.insert(i + rng.choice([1, 2]), Line('param', lines[i].text,
                                                  rng.choice([lines[i].tok, '1.0', 'true'])))
        return lines, 'dup_key'
    if op == 'rename_section' and secs:
        i = rng.choice(secs)
        lines[i].text = rng.choice(_SECTIONS + [_typo(rng, lines[i].text)])
        return lines, 'rename_section'
    if op == 'delete_section' and secs:
        k = rng.randrange(len(secs))
        end = secs[k + 1] if k + 1 < len(secs) else len(lines)
        del lines[secs[k]:end]
        return lines, 'delete_section'
    return lines, 'noop'


def damage(rng: random.Random, data: bytes) -> tuple[bytes, str]:
    """One damage to the raw bytes of a file (not a well-formed line edit)."""
    text_lines = data.split(b'\n')
    op = rng.choice(['insert', 'insert', 'delete', 'indent', 'dedent', 'swap', 'dupline',
                     'replace'])
    if op == 'insert':
        pos = rng.randrange(len(data))
        ins = rng.choice([b'\t', b':', b'"', b"'", b'\x01', b'\x7f', b'\xff', b'\x00', b'{',
                          b'[', b'&', b'*', b'!', b'%', b'@', b'#', b'\n', b' ', b'- ',
                          b'\xc3', 'é'.encode(), b'\r'])
        return data[:pos] + ins + data[pos:], 'damage:insert'
    if op == 'delete':
        pos = rng.randrange(len(data))
        return data[:pos] + data[pos + 1:], 'damage:delete'
    i = rng.randrange(len(text_lines))
    if op == 'indent':
        text_lines[i] = b'  ' + text_lines[i]
    elif op == 'dedent':
        text_lines[i] = text_lines[i][2:] if text_lines[i].startswith(b'  ') else text_lines[i]
    elif op == 'swap' and i + 1 < len(text_lines):
        text_lines[i], text_lines[i + 1] = text_lines[i + 1], text_lines[i]
    elif op == 'dupline':
        text_lines.insert(i, text_lines[i])
    elif op == 'replace':
        return rng.choice([bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))),
                           b'- a\n- b\n', b'42\n', b'{}\n', b'"just a string"\n', b'~\n',
                           b'---\n', b'a: 1\n---\nb: 2\n', b'eha_sim: 5\n',
                           b'eha_sim:\n  ros__parameters: [1, 2]\n',
                           b'eha_sim:\n  ros__parameters:\n',
                           b'/**:\n  ros__parameters:\n    use_sim_time: true\n',
                           '\ufeffeha_sim:\n  ros__parameters:\n    m: 0.6\n'.encode()]), \
            'damage:replace'
    return b'\n'.join(text_lines), f'damage:{op}'


@dataclass
class Mutant:
    label: str
    data: bytes
    verdict: Verdict


def mutants() -> list[Mutant]:
    rng = random.Random(SEED)
    eha = (CONFIG / 'eha.yaml').read_bytes()
    paper = (CONFIG / 'paper.yaml').read_bytes()
    bases = {'eha': parse_lines(eha.decode()), 'paper': parse_lines(paper.decode())}
    out = []
    for _ in range(N_STRUCTURED):
        base = 'paper' if rng.random() < 0.25 else 'eha'
        lines, labels = bases[base], []
        for _ in range(1 if rng.random() < 0.85 else rng.randint(2, 3)):
            lines, label = mutate(rng, lines)
            labels.append(label)
        data = render(lines).encode()
        out.append(Mutant(f'{base}:' + '+'.join(labels), data, structured_model(lines)))
    for _ in range(N_DAMAGE):
        data, label = damage(rng, eha if rng.random() < 0.8 else paper)
        out.append(Mutant(label, data, model_of_text(data)))
    for n in range(0, len(eha), 10):
        out.append(Mutant('truncate', eha[:n], model_of_text(eha[:n])))
    return out


# ------------------------------------------------------------------------------ the tests


def _same(a: dict[str, dict[str, Any]], b: dict[str, dict[str, Any]]) -> list[str]:
    """Where ``a`` and ``b`` differ in value or type (``-0.0`` is not ``0.0``)."""
    diff = []
    for node in b:
        for name, want in b[node].items():
            got = a[node].get(name, '<missing>')
            if type(got) is not type(want) or got != want or (
                    isinstance(want, float) and math.copysign(1, got) != math.copysign(1, want)):
                diff.append(f'{node}.{name}: got {got!r}, file says {want!r}')
    return diff


def classify(m: Mutant, path: Path) -> tuple[str, str | None]:
    """(outcome, problem or None) of one mutant through ``load_params``."""
    path.write_bytes(m.data)
    v = m.verdict
    try:
        got = P.load_params(path)
    except P.ParamError as exc:
        msg = str(exc)
        if v.accepted:
            return 'refused', f'refused a file the model accepts: {msg}'
        if '\n' in msg or not msg.startswith(f'{path}: '):
            return 'refused', f'message is not one line naming the file: {msg!r}'
        if v.names and not any(n in msg for n in v.names):
            return 'refused', f'message names none of {sorted(v.names)}: {msg}'
        return f'refused: names the {v.kind}', None
    except Exception as exc:  # noqa: BLE001 - the point: nothing else may escape
        return 'crashed', f'{type(exc).__name__}: {exc}'
    if not v.accepted:
        return 'accepted', f'accepted a file the model refuses ({sorted(v.names)})'
    diff = _same(got, v.values)
    if diff:
        return 'accepted', 'loaded values are not what the file says: ' + '; '.join(diff[:3])
    return 'accepted: exactly the file, defaults elsewhere', None


def test_fuzz_params_files(tmp_path: Path) -> None:
    t0 = time.perf_counter()
    ms = mutants()
    t_gen = time.perf_counter() - t0
    path = tmp_path / 'mutant.yaml'
    counts: Counter[str] = Counter()
    labels: Counter[str] = Counter()
    failures = []
    results = []
    for m in ms:
        outcome, problem = classify(m, path)
        counts[outcome] += 1
        labels[m.label.split(':', 1)[-1].split('+')[0] if 'damage' not in m.label
               else m.label] += 1
        results.append(outcome)
        if problem is not None:
            failures.append(f'{m.label}: {problem}\n--- file ---\n{m.data[:4000]!r}')
    t_all = time.perf_counter() - t0
    print(f'\nparams fuzz: {len(ms)} mutants (seed {SEED}) in {t_all:.1f} s '
          f'(generation and model {t_gen:.1f} s)')
    for outcome, n in sorted(counts.items()):
        print(f'  {n:5d}  {outcome}')
    print('  by mutation: ' + ', '.join(f'{k} {n}' for k, n in sorted(labels.items())))
    assert len(ms) >= 2000
    assert not failures, f'{len(failures)} bad outcomes; first:\n' + '\n\n'.join(failures[:3])
    accepted = sum(n for k, n in counts.items() if k.startswith('accepted'))
    assert accepted >= 200 and len(ms) - accepted >= 1000, counts  # both kinds exercised
    _commands_follow_the_loader(ms, results, tmp_path)


def _run(main: Any, argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = int(main(argv) or 0)
        except SystemExit as exc:  # argparse
            rc = int(exc.code or 0)
    return rc, out.getvalue(), err.getvalue()


def _cheap(values: dict[str, dict[str, Any]]) -> bool:
    """A loop that runs in well under a second (0.05 s at <= 20 kHz, plant steps >= 10 us)."""
    return (values['eha_sim']['rate_hz'] <= 2e4 and values['eha_controller']['rate_hz'] <= 2e4
            and values['eha_sim']['max_step'] >= 1e-5)


def _commands_follow_the_loader(ms: list[Mutant], results: list[str], tmp_path: Path) -> None:
    """``eha sim`` and ``eha check`` on a seeded subset: they do what the loader says."""
    from eha_control.cli import check, sim

    rng = random.Random(SEED + 1)
    refused = [m for m, r in zip(ms, results) if r.startswith('refused')]
    accepted = [m for m, r in zip(ms, results) if r.startswith('accepted')
                and _cheap(m.verdict.values)]
    picked = rng.sample(refused, N_COMMANDS // 2) + rng.sample(accepted, N_COMMANDS // 2)
    t0 = time.perf_counter()
    for k, m in enumerate(picked):
        f = tmp_path / f'cmd{k}.yaml'
        f.write_bytes(m.data)
        try:
            values, expect = P.load_params(f), None
        except P.ParamError as exc:
            values, expect = None, str(exc)
        rc, out, err = _run(sim.main, ['--params', str(f), '--duration', '0.05', '--json'])
        rc2, out2, err2 = _run(check.main, [str(f), '--points', '2', '--json'])
        if expect is not None:
            assert (rc, err, out) == (2, f'eha sim: {expect}\n', ''), (m.label, rc, err)
            assert (rc2, err2, out2) == (2, f'eha check: {expect}\n', ''), (m.label, rc2, err2)
            continue
        assert rc in (0, 1) and rc2 in (0, 1), (m.label, rc, err, rc2, err2)
        res, chk = json.loads(out), json.loads(out2)
        sv, cv = values['eha_sim'], values['eha_controller']
        assert (res['rate_hz'], res['case'], res['seed'], res['noise'], res['observer'],
                res['delay']) == (cv['rate_hz'], sv['load_case'], sv['seed'], sv['noise'],
                                  cv['observer'], cv['delay_comp']), m.label
        assert chk['rate_hz'] == cv['rate_hz'] and chk['params'] == str(f), m.label
    print(f'  commands: eha sim and eha check on {len(picked)} mutants '
          f'({N_COMMANDS // 2} refused, {N_COMMANDS // 2} accepted) in '
          f'{time.perf_counter() - t0:.1f} s')
