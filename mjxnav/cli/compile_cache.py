"""JAX's persistent compilation cache for the command lines (on by default).

A second `python -m mjxnav.train` of the same configuration (on the same machine, jax and
device) loads its compiled programs from disk instead of compiling them again: XLA keys every
entry by the program, the jax version, the device and the compile options, so an entry is never
used for anything else. Which folder, first match wins:

1. `--no-compile-cache` on the command line, or `MJXNAV_COMPILE_CACHE=off` (also `0`, `none`,
   `false`, empty): no persistent cache;
2. `--compile-cache DIR` on the command line;
3. `JAX_COMPILATION_CACHE_DIR` when already set (jax's own variable; the tests set it);
4. `MJXNAV_COMPILE_CACHE=DIR`;
5. `$XDG_CACHE_HOME/mjxnav/xla`, else `~/.cache/mjxnav/xla`, where JAX's default backend is an
   accelerator; on a CPU-only machine the cache is off unless 2-4 asks for it, because XLA:CPU
   logs a two-line "could lead to SIGILL" error for every program it loads from the cache
   (it compares tuning flags such as +prefer-no-gather as if they were CPU features; the
   programs run fine), which would bury the command's own output.

Programs that compile in under `MIN_COMPILE_TIME_S` are not stored (jax's
`JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS` overrides it). `enable` must run before the
process compiles anything: jax opens the cache at its first compilation.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import jax

from mjxnav.errors import UsageError

OFF_WORDS = ("", "0", "off", "none", "false", "no")
"""Values of MJXNAV_COMPILE_CACHE that turn the cache off."""

MIN_COMPILE_TIME_S = 0.5
"""Programs compiled faster than this are not written to the cache (jax's default is 1 s)."""


def default_dir() -> Path:
    """`$XDG_CACHE_HOME/mjxnav/xla`, else `~/.cache/mjxnav/xla`."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mjxnav" / "xla"


def pop_flags(argv: list[str]) -> tuple[list[str], str | None]:
    """(argv without `--no-compile-cache` and `--compile-cache DIR` / `--compile-cache=DIR`,
    the choice: "off", DIR or None when neither was given). The last flag given wins."""
    rest, choice, it = [], None, iter(argv)
    for arg in it:
        if arg == "--no-compile-cache":
            choice = "off"
        elif arg == "--compile-cache":
            choice = next(it, None)
            if choice is None or choice.startswith("--"):
                raise UsageError("--compile-cache needs a folder (or give --no-compile-cache)")
        elif arg.startswith("--compile-cache="):
            choice = arg.split("=", 1)[1]
        else:
            rest.append(arg)
    return rest, choice


def resolve(choice: str | None = None) -> Path | None:
    """The cache folder the rules of the module docstring pick, or None for no cache."""
    if choice == "off":
        return None
    if choice:
        return Path(choice).expanduser()
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"]).expanduser()
    if "MJXNAV_COMPILE_CACHE" in os.environ:
        value = os.environ["MJXNAV_COMPILE_CACHE"].strip()
        return None if value.lower() in OFF_WORDS else Path(value).expanduser()
    return None if jax.default_backend() == "cpu" else default_dir()


def enable(choice: str | None = None) -> Path | None:
    """Point jax's persistent cache at `resolve(choice)` (creating the folder); returns it, or
    None when off. A folder that cannot be created leaves the cache off with a note on stderr:
    a cache is a speed-up, never a reason to fail."""
    folder = resolve(choice)
    if folder is None:
        jax.config.update("jax_compilation_cache_dir", None)
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"note: compile cache off: cannot create {folder} ({e.strerror or e})", file=sys.stderr)
        jax.config.update("jax_compilation_cache_dir", None)
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    return folder
