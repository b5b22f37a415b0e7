"""Every ``lpvcert`` command line shown in README.md and docs/*.md is accepted by the CLI.

* each command in a ```bash / ```console / ```sh block (a line, or a ``&&`` / ``;`` segment,
  starting with ``lpvcert ``; ``\\`` continuations joined, ``$ `` prompts and ``#`` comments
  dropped) is parsed by ``lpvcert.cli.build_parser()``: the command exists and every option is
  accepted with its value;
* the cheap ones (``check`` and ``verify --sampled`` of a committed certificate) are run for
  real in a temporary directory with examples/ and certificates/ linked in, and exit 0;
* every option named in a synopsis block (an unlabelled block whose lines start with
  ``lpvcert COMMAND``) and in the option tables of docs/cli.md is an option of that command.
"""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
FENCE = re.compile(r"^```(\w*)\s*$")
SHELL = {"bash", "console", "sh", "shell"}
OPTION = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*)")


def _fenced(path):
    """(language, lines, first line number) of every fenced block of a markdown page."""
    lines, out, i = path.read_text().splitlines(), [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        j = i + 1
        while j < len(lines) and lines[j].strip() != "```":
            j += 1
        out.append((m.group(1), lines[i + 1:j], i + 2))
        i = j + 1
    return out


def _shell_commands():
    """pytest params of (argv after 'lpvcert') for every lpvcert command in a shell block."""
    out = []
    for path in PAGES:
        for lang, lines, first in _fenced(path):
            if lang not in SHELL:
                continue
            logical, start, buf = [], None, ""
            for k, line in enumerate(lines):
                text = line[2:] if lang == "console" and line.startswith("$ ") else line
                if start is None:
                    start = first + k
                if text.rstrip().endswith("\\"):
                    buf += text.rstrip()[:-1] + " "
                    continue
                logical.append((start, buf + text))
                buf, start = "", None
            for lineno, text in logical:
                words = shlex.split(text, comments=True)
                segment = []
                for w in words + ["&&"]:
                    if w in ("&&", ";", "||", "|"):
                        if segment and segment[0] == "lpvcert":
                            out.append(pytest.param(segment[1:], id=f"{path.relative_to(ROOT)}:{lineno}"))
                        segment = []
                    else:
                        segment.append(w)
    return out


COMMANDS = _shell_commands()


def _parser():
    from lpvcert.cli import build_parser

    return build_parser()


def test_the_docs_show_commands():
    ids = {p.id.split(":")[0] for p in COMMANDS}
    assert "README.md" in ids and os.path.join("docs", "index.md") in ids
    assert len(COMMANDS) >= 6


@pytest.mark.parametrize("argv", COMMANDS)
def test_documented_command_parses(argv):
    from lpvcert.cli import CLIError

    try:
        args = _parser().parse_args(argv)
    except CLIError as exc:            # the CLI's own one-line argument error
        pytest.fail(f"lpvcert {' '.join(argv)}: {exc}")
    assert args.command == argv[0] and callable(args._run)


def _cheap(argv):
    """check of a model, and verify --sampled of a committed certificate."""
    if argv[:1] == ["check"]:
        return True
    return argv[:1] == ["verify"] and "--sampled" in argv and argv[1].startswith("certificates/") \
        and "--model" not in argv


CHEAP = [p for p in COMMANDS if _cheap(p.values[0])]


def test_some_documented_commands_are_cheap_enough_to_run():
    kinds = {p.values[0][0] for p in CHEAP}
    assert kinds == {"check", "verify"}, kinds


@pytest.mark.parametrize("argv", CHEAP)
def test_cheap_documented_command_runs(argv, tmp_path):
    for name in ("examples", "certificates"):
        (tmp_path / name).symlink_to(ROOT / name, target_is_directory=True)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    r = subprocess.run([sys.executable, "-m", "lpvcert", *argv], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, f"lpvcert {' '.join(argv)} -> exit {r.returncode}: {r.stderr[-2000:]}"
    if argv[0] == "verify":
        assert "SAMPLED" in r.stdout or "sampled" in r.stdout, r.stdout[-2000:]


def _options_of():
    """{command: set of its option strings} from the CLI's parser."""
    parser = _parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return {name: {o for a in p._actions for o in a.option_strings} for name, p in sub.choices.items()}


def _synopsis_options():
    """(where, command, option) for every option of the synopsis blocks of every page."""
    out = []
    for path in PAGES:
        for lang, lines, first in _fenced(path):
            if lang:
                continue
            command = None
            for k, line in enumerate(lines):
                m = re.match(r"^lpvcert ([a-z]+)\b", line)
                if m:
                    command = m.group(1)
                elif not line.startswith(" "):
                    command = None              # an output line, not a synopsis
                if command is None:
                    continue
                for opt in OPTION.findall(line.split("  # ")[0]):
                    out.append((f"{path.relative_to(ROOT)}:{first + k}", command, opt))
    return out


def _table_options():
    """(where, command, option) for the option tables under '## `lpvcert CMD`' of docs/cli.md."""
    out, command = [], None
    path = ROOT / "docs" / "cli.md"
    for k, line in enumerate(path.read_text().splitlines(), 1):
        m = re.match(r"^##+ `lpvcert ([a-z]+)`", line)
        if m:
            command = m.group(1)
        elif line.startswith("## "):
            command = None
        if command and line.startswith("| `--"):
            first_column = line.split("|")[1]
            for opt in OPTION.findall(first_column):
                out.append((f"docs/cli.md:{k}", command, opt))
    return out


def test_documented_options_exist():
    known = _options_of()
    synopsis, tables = _synopsis_options(), _table_options()
    assert len(synopsis) > 40 and len(tables) > 20
    bad = [f"{where}: lpvcert {cmd} {opt}" for where, cmd, opt in synopsis + tables
           if cmd not in known or opt not in known[cmd]]
    assert not bad, "options the CLI does not have: " + "; ".join(bad)


def _section_text(path, heading):
    """The text of a page from the heading '## `lpvcert CMD`' to the next '## ' heading."""
    text = path.read_text()
    m = re.search(rf"^## `{re.escape(heading)}`\s*$(.*?)(?=^## |\Z)", text, flags=re.S | re.M)
    return m.group(1) if m else ""


# where each command's options are documented (campaign has its own page)
OPTION_PAGES = {"check": "cli.md", "synthesize": "cli.md", "verify": "cli.md", "simulate": "cli.md",
                "report": "cli.md", "campaign": "campaign.md"}


def test_every_option_is_documented():
    """Each option of each command is named in its command's section of docs/cli.md (campaign:
    anywhere in docs/campaign.md)."""
    known = _options_of()
    assert set(known) == set(OPTION_PAGES), f"commands without a documentation page: {set(known) ^ set(OPTION_PAGES)}"
    missing = []
    for command, options in known.items():
        page = ROOT / "docs" / OPTION_PAGES[command]
        text = page.read_text() if command == "campaign" else _section_text(page, f"lpvcert {command}")
        assert text, f"{page.name} has no section '## `lpvcert {command}`'"
        named = set(OPTION.findall(text))
        missing += [f"lpvcert {command} {o}" for o in sorted(options - {"-h", "--help", "--debug"}) if o not in named]
    assert not missing, "options without documentation: " + "; ".join(missing)


def test_the_method_option_names_every_registered_method():
    from lpvcert import methods

    row = next(line for line in (ROOT / "docs" / "cli.md").read_text().splitlines() if line.startswith("| `--method M`"))
    named = set(re.findall(r"`([a-z0-9.-]+)`", row.split("|")[2]))
    assert set(methods.names()) <= named, f"docs/cli.md --method does not name {set(methods.names()) - named}"
    for kind in {m.model_type for m in methods.all_methods()}:      # the default of every model type
        default = methods.default_for(SimpleNamespace(type=kind)).name
        assert f"`{default}`" in row.split("|")[3], f"docs/cli.md --method: the default {default} is not named"
