"""The README's and docs' commands: every `python -m ...` names a module that runs, with the
flags it is given. The README's two install-and-run lines are what CI itself runs (.ci/run)."""

import importlib
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _commands():
    """(file, argv) of every `python -m MODULE ...` line inside the docs' bash blocks."""
    out = []
    for path in DOCS:
        for block in re.findall(r"```bash\n(.*?)```", path.read_text(), flags=re.S):
            for line in block.splitlines():
                for part in line.split("&&"):
                    part = part.split("  #")[0].strip()
                    if part.startswith("python -m ") and "pytest" not in part and "pip" not in part:
                        out.append((path.name, shlex.split(part)[2:]))
    return out


COMMANDS = _commands()


def test_the_docs_hold_commands():
    modules = {argv[0] for _, argv in COMMANDS}
    assert {"mjxnav.train", "mjxnav.evaluate", "mjxnav.sweep", "mjxnav.render", "mjxnav.export",
            "mjxnav.sim2sim", "mjxnav.arena"} <= modules


@pytest.mark.parametrize("module", sorted({argv[0] for _, argv in COMMANDS}))
def test_every_module_named_has_a_main(module):
    mod = importlib.import_module(module)
    assert callable(getattr(mod, "main", None)), f"{module} has no main()"


@pytest.mark.parametrize("doc,argv", COMMANDS, ids=[" ".join(a)[:60] for _, a in COMMANDS])
def test_every_flag_is_known(doc, argv, capsys):
    """Each command's flags are ones its parser knows: its --help lists every long option used
    (placeholders such as runs/<run> are not run here; the slow tier runs the commands)."""
    module = importlib.import_module(argv[0])
    subcommand = argv[1:2] if len(argv) > 1 and not argv[1].startswith("-") else []
    try:
        code = module.main([*subcommand, "--help"])
    except SystemExit as stop:
        code = stop.code
    assert code in (0, None)
    helptext = capsys.readouterr().out
    for flag in (a.split("=")[0] for a in argv[1:] if a.startswith("--")):
        stem = flag.replace("_", "-")
        dotted = stem.split(".")[0]
        assert stem in helptext or flag in helptext or dotted in helptext, (
            f"{doc}: `{' '.join(argv)}`: {flag} not in {argv[0]} --help")
