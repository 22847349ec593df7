"""The README and docs/: what they quote is checked against the code.

* the README stays short (<= 200 lines), keeps the two quick-start commands, draws every
  topic and service of the contract, lists the ``eha`` subcommands as ``cli.main`` has them,
  and maps every document of docs/ (and links only ones that exist);
* every ``eha ...`` command quoted in the README or docs/ parses with its subcommand's own
  parser (a synopsis like ``eha sim [--case 1|2]``: each of its options exists);
* every file of the repository the docs name exists;
* the figure blocks of docs/control.md regenerate to the same text (``doc_figures.py``);
* every other table of measured figures says when and how it was measured
  (``<!-- measured: DATE, COMMAND -->``), and its command parses too; the benchmark keys of
  docs/performance.md are checked against ``eha bench --json`` in test_bench.py.
"""

from __future__ import annotations

import argparse
import importlib
import re
import shlex
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
README = REPO / 'README.md'
DOCS = sorted((REPO / 'docs').glob('*.md'))
ALL = [README, *DOCS]


def _text(p: Path) -> str:
    return p.read_text(encoding='utf-8')


# -- the README --------------------------------------------------------------------------

def test_readme_is_short_and_keeps_the_quick_start() -> None:
    text = _text(README)
    assert len(text.splitlines()) <= 200, len(text.splitlines())
    block = text.split('## Quick start', 1)[1].split('```sh\n', 1)[1].split('```', 1)[0]
    assert block == 'make demo\nmake test\n', block


def test_readme_picture_has_every_topic_and_service() -> None:
    from eha_msgs_py import contract as C

    text = _text(README)
    mermaid = text.split('```mermaid', 1)[1].split('```', 1)[0]
    for t in C.TOPICS:
        assert t.name in mermaid, t.name
    for s in C.SERVICES:
        assert s.name in mermaid, s.name


def test_readme_command_table_is_cli_main() -> None:
    from eha_control.cli.main import COMMANDS

    text = _text(README)
    block = text.split('<!-- commands:begin -->\n', 1)[1].split('<!-- commands:end -->', 1)[0]
    want = ['| command | what it does |', '|---|---|']
    want += [f'| `eha {name}` | {help_} |' for name, (_, help_) in COMMANDS.items()]
    assert block.strip().splitlines() == want


def test_readme_maps_every_document_and_links_only_real_ones() -> None:
    text = _text(README)
    for d in DOCS:
        assert f'](docs/{d.name})' in text, f'README does not link docs/{d.name}'
    for doc in ALL:
        for target in re.findall(r'\]\(([^)#\s]+)\)', _text(doc)):
            if target.startswith(('http://', 'https://')):
                continue
            assert (doc.parent / target).exists(), (doc.name, target)


# -- files the docs name -----------------------------------------------------------------

_PATH = re.compile(r'`((?:eha_control|eha_sim|eha_msgs_py|test|config|docs)/[\w/.-]+'
                   r'\.(?:py|yaml|md))`')


def test_every_file_the_docs_name_exists() -> None:
    missing = [(doc.name, p) for doc in ALL for p in _PATH.findall(_text(doc))
               if not (REPO / p).exists()]
    assert not missing, missing


# -- the commands they quote ---------------------------------------------------------------

def quoted_commands(text: str) -> list[tuple[str, str]]:
    """Every ``eha SUBCOMMAND ...``: ('example', command) from code blocks (a line, with
    ``\\`` and ``[`` continuation lines joined; ``$ `` and ``.venv/bin/`` prefixes and ``#``
    comments dropped) and from ``<!-- measured: DATE, COMMAND -->``; ('mention', text) from
    inline code spans, which may be fragments (``eha run --set``).  Output lines
    (``eha run: ...``) are not commands."""
    out: list[tuple[str, str]] = []
    for block in re.findall(r'```[a-z]*\n(.*?)```', text, flags=re.S):
        lines = block.splitlines()
        joined: list[str] = []
        for ln in lines:
            if joined and (joined[-1].endswith('\\') or re.match(r'\s+\[', ln)):
                joined[-1] = joined[-1].rstrip('\\') + ' ' + ln.strip()
            else:
                joined.append(ln)
        for ln in joined:
            ln = re.sub(r'^\s*(\$\s+)?(\.venv/bin/)?', '', ln)
            ln = re.split(r'\s+#', ln, maxsplit=1)[0].strip()
            if re.match(r'eha [a-z]+(\s|$)', ln):
                out.append(('example', ln))
    prose = re.sub(r'```.*?```', '', text, flags=re.S)
    out += [('mention', c) for c in re.findall(r'`(eha [a-z]+(?:\s[^`]*)?)`', prose)]
    out += [('example', m.split(',', 1)[1].split('(')[0].strip())
            for m in re.findall(r'<!-- measured: ([^>]*?) -->', text)
            if m.split(',', 1)[1].strip().startswith('eha ')]
    return out


class _Parsed(Exception):
    def __init__(self, parser: argparse.ArgumentParser, ns: argparse.Namespace) -> None:
        self.parser, self.ns = parser, ns


def _parse(sub: str, argv: list[str], monkeypatch: pytest.MonkeyPatch
           ) -> argparse.ArgumentParser:
    """Run ``eha SUB ARGV`` only as far as its argparse: the parser, or SystemExit(2) (also
    when the command catches argparse's exit itself and returns)."""
    from eha_control.cli.main import COMMANDS

    real = argparse.ArgumentParser.parse_args

    def stop(self, args=None, namespace=None):  # noqa: ANN001
        ns = real(self, args, namespace)
        raise _Parsed(self, ns)

    monkeypatch.setattr(argparse.ArgumentParser, 'parse_args', stop)
    module = importlib.import_module(COMMANDS[sub][0])
    try:
        rc = module.main(argv)
    except _Parsed as got:
        return got.parser
    finally:
        monkeypatch.undo()
    raise SystemExit(rc)


def _all_options(parser: argparse.ArgumentParser) -> set[str]:
    opts = set(parser._option_string_actions)  # noqa: SLF001
    for a in parser._actions:  # noqa: SLF001 - subcommands (eha bag info/repair)
        if isinstance(a, argparse._SubParsersAction):  # noqa: SLF001
            for p in a.choices.values():
                opts |= _all_options(p)
    return opts


def _commands() -> list[tuple[str, str, str]]:
    return sorted({(doc.name, kind, c) for doc in ALL for kind, c in quoted_commands(_text(doc))})


def test_the_docs_quote_commands() -> None:
    cmds = {c for _, kind, c in _commands() if kind == 'example'}
    assert len(cmds) > 20
    for sub in ('sim', 'check', 'run', 'report', 'bag', 'compare', 'robust', 'bench'):
        assert any(c.startswith(f'eha {sub}') for c in cmds), sub


@pytest.mark.parametrize(('doc', 'kind', 'command'), _commands())
def test_every_quoted_command_parses(doc: str, kind: str, command: str,
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """An example (a code block) parses with its subcommand's parser; a usage line or a
    mention in the text names only options that exist."""
    from eha_control.cli.main import COMMANDS

    words = command.split()
    sub = words[1]
    assert sub in COMMANDS, (doc, command)
    synopsis = kind == 'mention' or any(ch in command for ch in '[|…') or '...' in command
    if synopsis:  # a usage line: every --option it names exists
        parser = _parse(sub, ['info', 'X'] if sub == 'bag' else
                        (['X'] if sub in ('check', 'report') else []), monkeypatch)
        named = set(re.findall(r'--[a-z][a-z0-9-]*', command))
        assert named <= _all_options(parser), (doc, command, named - _all_options(parser))
        return
    argv = shlex.split(command)[2:]
    # placeholders (FILE, DIR, BAG, NODE.PARAM=V): a value of the right shape
    argv = ['X' if re.fullmatch(r'[A-Z][A-Z_]*', a) else a for a in argv]
    try:
        _parse(sub, argv, monkeypatch)
    except SystemExit as exc:
        pytest.fail(f'{doc}: `{command}` does not parse (exit {exc.code})')


# -- figures -----------------------------------------------------------------------------

def test_measured_tables_say_when_and_how() -> None:
    """Every table of docs/performance.md and docs/control.md is generated (a figures
    block), dated (``<!-- measured: YYYY-MM-DD, COMMAND -->``) or marked as reference."""
    for doc in (REPO / 'docs' / 'performance.md', REPO / 'docs' / 'control.md'):
        lines = _text(doc).splitlines()
        inside = False
        for i, ln in enumerate(lines):
            if ln.startswith('<!-- figures:'):
                inside = ln.endswith('begin -->')
            if inside or not re.match(r'\|\s*-{3}', ln):
                continue
            above = lines[i - 2] if i >= 2 else ''
            assert re.match(r'<!-- (measured: \d{4}-\d{2}-\d{2}, .+|table: reference.*) -->',
                            above), (doc.name, i, lines[i - 1])


@pytest.mark.slow
def test_the_figure_blocks_are_current() -> None:
    """docs/control.md's tables from seeded runs equal what the code gives now (about 15 s;
    ``python test/doc_figures.py`` rewrites them)."""
    import doc_figures

    have = doc_figures.blocks_in(_text(doc_figures.DOC))
    assert set(have) == set(doc_figures.BLOCKS)
    for name, make in doc_figures.BLOCKS.items():
        assert have[name] == make(), (
            f'docs/control.md figures:{name} is stale: python test/doc_figures.py')
