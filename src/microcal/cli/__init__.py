"""The ``microcal`` command: parse arguments, call a pipeline, print results.

Thin by design: each stage adds its commands from its own module of this
package, ``microcal.cli.<stage>`` (the static table :data:`COMMANDS`), heavy
imports happen inside the commands (so ``microcal --help`` is quick), and
every :class:`MicrocalError` becomes one line on stderr with exit code 2.

Example::

    microcal demo --quick
    microcal simulate perspective --preset 10mm-5.9 --grid 3x3 --out data/
    microcal calibrate data/ --method mcco --lens k1-k2 --out camera.json
"""

from __future__ import annotations

import os
import signal
import sys


def _early_interrupt(signum, frame):  # pragma: no cover - start-up only
    os.write(2, b"microcal: interrupted\n")
    os._exit(128 + signum)


# Ctrl-C while the command's libraries load: one line and 130, not a traceback
# (only when this process is the microcal command, not a test importing us nor a
# worker process that multiprocessing starts by re-running the command's module;
# ``python -m microcal.cli`` imports this package while ``sys.argv[0]`` is "-m")
def _is_command_process() -> bool:
    import multiprocessing

    # a spawned child gets its name before it re-imports the main module, its parent only later
    return (os.path.basename(sys.argv[0] if sys.argv else "") in ("microcal", "__main__.py", "-m")
            and multiprocessing.current_process().name == "MainProcess" and multiprocessing.parent_process() is None)


def _stop_resource_tracker() -> None:
    """At exit, after multiprocessing's own exit hook has released its
    semaphores: stop and reap the resource tracker (started by dask or the
    demo's branch), so no process of the command outlives it."""
    rt = sys.modules.get("multiprocessing.resource_tracker")
    if rt is not None:
        try:
            rt._resource_tracker._stop()
        except Exception:  # noqa: BLE001 - best effort: the tracker also ends after this process
            pass


if _is_command_process():
    for _sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(_sig, _early_interrupt)
    import atexit

    # registered before multiprocessing.util registers its exit hook, so it runs after it (last in, first out)
    if "multiprocessing.util" not in sys.modules:
        atexit.register(_stop_resource_tracker)


import typer  # noqa: E402

from microcal import __version__  # noqa: E402
from microcal.cli import (calibrate, convert, correspond, demo, detect, info, init, inspect, report,  # noqa: E402
                          simulate, study, target, telecentric)
from microcal.errors import Interrupted, MicrocalError  # noqa: E402

app = typer.Typer(
    name="microcal",
    help=(
        "Calibrate and measure with normal-case ultra-close-range and telecentric cameras.\n\n"
        "Example: microcal demo --quick"
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

#: The stage modules that add commands, in the order of the help text.
STAGES = ("info", "init", "simulate", "detect", "correspond", "calibrate", "convert", "target", "telecentric", "inspect",
          "study", "report", "demo")


def _version(value: bool):
    if value:
        typer.echo(f"microcal {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
    limit: list[str] = typer.Option(None, "--limit", metavar="NAME=VALUE",
                                    help="Raise a resource limit (repeatable), e.g. --limit max_image_pixels=1e9; "
                                         "names: microcal.limits.DEFAULTS."),
):
    """microcal: calibration for cameras ordinary tools cannot handle."""
    if limit:
        from microcal import limits

        limits.set_limits(**dict(limits.parse_assignment(x) for x in limit))


#: The command table: stage name -> the module that adds its commands (a
#: static table, so a missing module is an ImportError at start-up, never a
#: silently absent command).  Each module imports its heavy dependencies
#: inside its commands, so ``microcal --help`` stays quick.
COMMANDS = {
    "info": info, "init": init, "simulate": simulate, "detect": detect, "correspond": correspond,
    "calibrate": calibrate, "convert": convert, "target": target, "telecentric": telecentric,
    "inspect": inspect, "study": study, "report": report, "demo": demo,
}
for _stage in STAGES:
    COMMANDS[_stage].register(app)


#: Signals received by this run (Typer turns an interruption into a return value).
_SIGNALLED: list[int] = []


def _raise_interrupted(signum, frame):
    _SIGNALLED.append(int(signum))
    raise Interrupted(signum)


def _install_signals() -> dict:
    """SIGINT and SIGTERM raise :class:`Interrupted` in the main thread, so
    every ``finally`` (temporary files, worker pools, clusters) runs."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}
    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        old[sig] = signal.signal(sig, _raise_interrupted)
    return old


def _interrupt_code(exc: BaseException | None) -> int | None:
    """The exit code of an interruption found in ``exc`` or its causes."""
    seen = 0
    while exc is not None and seen < 20:
        if isinstance(exc, Interrupted):
            return exc.exit_code
        if isinstance(exc, KeyboardInterrupt):
            return 130
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return None


def _interrupted(code: int) -> int:
    # no more signals while the message is printed and the caller exits
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(sig, signal.SIG_IGN)
        except (ValueError, OSError):  # pragma: no cover - not the main thread
            pass
    # an output written before the signal goes too: an interrupted run leaves none of its outputs
    io = sys.modules.get("microcal.io")
    gone = io.remove_created() if io is not None else []
    if not _SIGNALLED or _SIGNALLED[-1] != 0:
        extra = f" (removed {', '.join(map(str, gone[:3]))}, written before the signal)" if gone else ""
        print(f"microcal: interrupted{extra}", file=sys.stderr)
        _SIGNALLED.append(0)  # printed
    return code


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the app, turning user errors into one line and exit 2.

    SIGINT ends with "interrupted" and exit 130, SIGTERM with 143; outputs
    are written atomically, so an interrupted command leaves none half
    written.
    """
    old = _install_signals()
    _SIGNALLED.clear()
    if "microcal.io" in sys.modules:
        sys.modules["microcal.io"].begin_run()
    from microcal import limits

    try:
        with limits.raised():  # --limit holds for this run only
            code = _run(argv)
        if _SIGNALLED and code in (0, 130, 128 + _SIGNALLED[0]):
            return _interrupted(128 + _SIGNALLED[0])
        if code == 130:  # Typer's return value for an interruption it caught
            return _interrupted(130)
        return code
    except KeyboardInterrupt as exc:  # a signal between the handlers
        return _interrupted(_interrupt_code(exc) or 130)
    finally:
        for sig, handler in old.items():
            try:
                signal.signal(sig, handler)
            except (ValueError, OSError, TypeError):  # pragma: no cover
                pass
        if _is_command_process():
            _reap_children()
            # the run is over and its outputs are whole: a signal during the interpreter's shutdown
            # (which restores the default handlers) must not kill the process with a signal status
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, signal.SIG_IGN)


def _reap_children() -> None:
    """No child process outlives the command: worker processes still alive
    are stopped and finished ones reaped (the resource tracker is stopped at
    exit, :func:`_stop_resource_tracker`)."""
    mp = sys.modules.get("multiprocessing")
    if mp is None:
        return
    for child in mp.active_children():
        child.terminate()
        child.join(2.0)


def _run(argv) -> int:
    try:
        rv = app(args=argv, standalone_mode=False)
        if isinstance(rv, int) and not isinstance(rv, bool) and rv != 0:
            return rv
    except MicrocalError as exc:
        msg = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
        print(f"microcal: error: {msg}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:
        return _interrupted(_interrupt_code(exc) or 130)
    except typer.Abort as exc:
        code = _interrupt_code(exc.__cause__ or exc.__context__)
        if code is not None:
            return _interrupted(code)
        print("microcal: aborted", file=sys.stderr)
        return 130
    except (typer.Exit, SystemExit) as exc:
        code = getattr(exc, "exit_code", None)
        if code is None:
            code = getattr(exc, "code", 0)
        return int(code or 0)
    except RecursionError:
        print("microcal: error: the input is nested too deeply to process (limit max_json_depth)", file=sys.stderr)
        return 2
    except MemoryError:
        print("microcal: error: out of memory; lower the input's size or the limits (--limit)", file=sys.stderr)
        return 2
    except Exception as exc:  # click usage errors
        if hasattr(exc, "show") and hasattr(exc, "exit_code"):  # click/typer usage errors
            exc.show()
            return 2
        code = _interrupt_code(exc)
        if code is not None:
            return _interrupted(code)
        if os.environ.get("MICROCAL_DEBUG"):
            raise
        first = str(exc).splitlines()[0] if str(exc) else ""
        print(
            f"microcal: internal error: {exc.__class__.__name__}: {first} "
            "(a bug: please report it; MICROCAL_DEBUG=1 shows the traceback)",
            file=sys.stderr,
        )
        return 1
    return 0
