"""acados' C output, captured around solves and builds and re-emitted through ``logging``.

libacados prints to C's ``stdout``: e.g. ``SQP_RTI: QP solver returned error status 3 QP
iteration 12.`` on every failed QP, also when the SQP loop is ours. Around each solver
call the controllers send it to an anonymous temporary file instead (below), and this
module turns what landed there into log records of the logger ``l4acados.acados`` (one
``DEBUG`` record per line) and into one summary line per run (``"acados reported 20
failed QPs (status 3: 20) ..."``, :func:`log_summary`, ``WARNING`` when QPs failed; also
at interpreter exit for what was not summed up yet).

How, and what it costs (one solver phase = :meth:`CCapture.begin` ... :meth:`CCapture.end`):

- on glibc (every manylinux Python): C's ``stdout`` is a variable (``FILE *stdout``) that
  ``printf``/``puts``/``fprintf(stdout, …)`` read at every call. A phase points it at an
  unbuffered ``FILE`` on the capture file and back: two pointer writes through ctypes,
  ~0.2 µs, no system call, and descriptor 1 is never touched (so Python's own output,
  pytest's capture or a notebook's are not disturbed);
- elsewhere (or with ``L4ACADOS_CAPTURE=fd``): descriptor 1 itself is redirected. At the
  first capture C's ``stdout`` is made unbuffered (``fflush`` then
  ``setvbuf(stdout, NULL, _IONBF, 0)``), so no ``fflush`` is needed per call; a phase is
  ``os.dup2(1, saved_fd)`` (re-read where descriptor 1 points now), ``os.dup2(capture_fd,
  1)`` and ``os.dup2(saved_fd, 1)``: three system calls, 2–6 µs on a loaded machine;
- builds (:meth:`CCapture.captured`) always redirect descriptor 1, which also catches what
  child processes such as ``make`` print;
- whether anything was printed is the capture file's offset (``os.lseek``), read only
  when asked (:meth:`CCapture.poll`: after a failed solve, at the summary, at exit); the
  lines are parsed then, and the file is emptied.

``L4ACADOS_VERBOSE=1`` in the environment or :func:`set_verbose` lets acados' output
through unchanged (nothing is redirected). Python's own ``sys.stdout`` is never touched
during a phase (no Python code runs inside a solver call).
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import logging
import os
import re
import tempfile
from collections import Counter
from collections.abc import Iterator

__all__ = ["CCapture", "CapturedOutput", "capture", "capture_acados_output", "log_summary",
           "set_verbose", "verbose"]

logger = logging.getLogger("l4acados.acados")

_QP_FAILURE = re.compile(r"QP solver returned error status (\d+)")
_IONBF = 2  # glibc / POSIX value of _IONBF


def _env_verbose() -> bool:
    return os.environ.get("L4ACADOS_VERBOSE", "").strip().lower() not in ("", "0", "false",
                                                                           "no", "off")


def _libc() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(None)
    except OSError:
        return None


def _unbuffer_c_stdout(libc: ctypes.CDLL) -> None:
    """``fflush(stdout); setvbuf(stdout, NULL, _IONBF, 0)`` on the C library's stdout."""
    with contextlib.suppress(Exception):
        stream = ctypes.c_void_p.in_dll(libc, "stdout")
        libc.fflush.argtypes = [ctypes.c_void_p]
        libc.setvbuf.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]
        libc.fflush(stream)
        libc.setvbuf(stream, None, _IONBF, 0)


def _stdout_swap(libc: ctypes.CDLL, fd: int):
    """``(the stdout variable, original FILE*, an unbuffered FILE* on fd)`` on glibc, or
    ``None`` where C's stdout cannot be swapped (not glibc, no symbol, fdopen fails)."""
    try:
        if not os.confstr("CS_GNU_LIBC_VERSION"):
            return None
        var = ctypes.c_void_p.in_dll(libc, "stdout")
        libc.fdopen.restype = ctypes.c_void_p
        libc.fdopen.argtypes = [ctypes.c_int, ctypes.c_char_p]
        libc.setvbuf.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]
        own = os.dup(fd)
        stream = libc.fdopen(own, b"a")
        if not stream:
            os.close(own)
            return None
        libc.setvbuf(stream, None, _IONBF, 0)
    except (AttributeError, OSError, ValueError):
        return None
    return var, var.value, stream


def _noop() -> None:
    return None


class CCapture:
    """Capture of what C code prints to stdout, per solver phase.

    ``begin()`` / ``end()`` bracket one solver call; ``poll()`` turns new output into log
    records. With verbose output both are no-ops. One instance per process
    (:data:`capture`): C's stdout and descriptor 1 are process-wide.
    """

    def __init__(self) -> None:
        self._fd = -1  # the capture file
        self._saved = -1  # fd path: where descriptor 1 pointed at the last begin()
        self._swap = None  # glibc path: (stdout variable, original FILE*, capture FILE*)
        self._depth = 0  # nesting of captured()
        self.mode = "none"  #: "stdout-swap", "fd" or "none" (not set up yet / verbose)
        self.qp_failures: Counter[int] = Counter()  #: QP solver status -> count, this run
        self.other_lines = 0  #: lines that are not QP failure messages, this run
        self._verbose = _env_verbose()
        self._bind()
        if hasattr(os, "register_at_fork"):  # a forked worker gets a capture file of its own
            os.register_at_fork(after_in_child=self._forget)

    def _forget(self) -> None:
        """In a forked child: drop the parent's capture file (set up again on first use)."""
        if self._swap is not None:
            var, original, _ = self._swap
            var.value = original
        self._fd, self._saved, self._swap, self._depth = -1, -1, None, 0
        self.mode = "none"
        self.qp_failures = Counter()
        self.other_lines = 0
        self._bind()

    # ----------------------------------------------------------------- switching
    def _bind(self) -> None:
        """Point begin/end at the no-ops (verbose), the lazy setup or the fast versions
        (instance attributes: one dict lookup per call)."""
        if self._verbose:
            self.begin = self.end = _noop
        elif self._fd < 0:
            self.begin, self.end = self._setup_then_begin, _noop
        elif self._swap is not None:
            var, original, stream = self._swap

            def begin() -> None:
                var.value = stream

            def end() -> None:
                var.value = original

            self.begin, self.end = begin, end
        else:
            fd, saved, dup2 = self._fd, self._saved, os.dup2

            def begin() -> None:
                dup2(1, saved, inheritable=False)
                dup2(fd, 1)

            def end() -> None:
                dup2(saved, 1)

            self.begin, self.end = begin, end

    def _setup(self) -> bool:
        """Create the capture file and choose the mechanism (once)."""
        if self._fd >= 0:
            return True
        try:
            saved = os.dup(1)
        except OSError:  # no descriptor 1 at all: nothing to capture
            self._verbose = True
            self._bind()
            return False
        self._file = tempfile.TemporaryFile(prefix="l4acados-acados-output-")
        self._fd, self._saved = self._file.fileno(), saved
        libc = _libc()
        if libc is not None and os.environ.get("L4ACADOS_CAPTURE", "") != "fd":
            self._swap = _stdout_swap(libc, self._fd)
        if self._swap is None and libc is not None:
            _unbuffer_c_stdout(libc)
        self.mode = "stdout-swap" if self._swap is not None else "fd"
        atexit.register(self._at_exit)
        self._bind()
        return True

    def _setup_then_begin(self) -> None:
        if self._setup():
            self.begin()

    @property
    def verbose(self) -> bool:
        """Whether acados' output goes through unchanged."""
        return self._verbose

    def set_verbose(self, verbose: bool = True) -> None:
        """``True``: let acados' output through (no redirection); ``False``: capture it."""
        if self._depth:
            raise RuntimeError("set_verbose() inside a captured() block")
        self._verbose = bool(verbose)
        self._bind()

    # ------------------------------------------------------------ slow, nestable
    @contextlib.contextmanager
    def captured(self) -> Iterator[None]:
        """Capture descriptor 1 for a block (builds, loading a solver; nestable; also
        catches what child processes such as ``make`` print). Polls at the end."""
        if self._verbose or (self._depth == 0 and not self._setup()):
            yield
            return
        if self._depth:
            self._depth += 1
            try:
                yield
            finally:
                self._depth -= 1
            return
        saved = os.dup(1)
        self._depth = 1
        os.dup2(self._fd, 1)
        try:
            with contextlib.suppress(Exception):  # C stdio buffered towards the old target
                libc = _libc()
                if libc is not None:
                    libc.fflush(None)
            yield
        finally:
            with contextlib.suppress(Exception):
                libc = _libc()
                if libc is not None:
                    libc.fflush(None)  # what C buffered inside the block lands in the file
            os.dup2(saved, 1)
            os.close(saved)
            self._depth = 0
            self.poll()

    # ------------------------------------------------------------------ reading
    def pending(self) -> int:
        """Bytes printed since the last :meth:`poll` (the capture file's offset)."""
        return os.lseek(self._fd, 0, os.SEEK_END) if self._fd >= 0 else 0

    def poll(self) -> list[str]:
        """New lines of acados output since the last call: each is logged (``DEBUG``,
        logger ``l4acados.acados``) and counted for the summary; the file is emptied."""
        if self._fd < 0:
            return []
        end = os.lseek(self._fd, 0, os.SEEK_END)
        if end == 0:
            return []
        data = os.pread(self._fd, end, 0)
        os.ftruncate(self._fd, 0)
        os.lseek(self._fd, 0, os.SEEK_SET)
        lines = [ln.strip() for ln in data.decode(errors="replace").splitlines()]
        lines = [ln for ln in lines if ln]
        for line in lines:
            m = _QP_FAILURE.search(line)
            if m:
                self.qp_failures[int(m.group(1))] += 1
            else:
                self.other_lines += 1
            logger.debug("acados: %s", line)
        return lines

    def summary(self, *, reset: bool = True) -> str | None:
        """One line on what acados printed since the last summary (``None``: nothing)."""
        self.poll()
        n = sum(self.qp_failures.values())
        if not n and not self.other_lines:
            return None
        parts = []
        if n:
            by = ", ".join(f"status {s}: {c}" for s, c in sorted(self.qp_failures.items()))
            parts.append(f"{n} failed QP{'s' if n != 1 else ''} ({by})")
        if self.other_lines:
            parts.append(f"{self.other_lines} other line{'s' if self.other_lines != 1 else ''}")
        text = ("acados reported " + " and ".join(parts) + " (its messages are in the debug "
                "log, logger 'l4acados.acados'; L4ACADOS_VERBOSE=1 prints them as they come)")
        if reset:
            self.qp_failures.clear()
            self.other_lines = 0
        return text

    def _at_exit(self) -> None:
        with contextlib.suppress(Exception):
            log_summary()


#: the process-wide capture (descriptor 1 is process-wide)
capture = CCapture()


def set_verbose(verbose: bool = True) -> None:
    """``verbose=True``: acados' C output goes to stdout unchanged (as
    ``L4ACADOS_VERBOSE=1``); ``False``: captured and re-emitted through ``logging``."""
    capture.set_verbose(verbose)


def verbose() -> bool:
    """Whether acados' C output goes through unchanged."""
    return capture.verbose


def log_summary(log: logging.Logger = logger) -> str | None:
    """Log the summary line (``WARNING`` when QPs failed, else ``INFO``) and start a new
    count; returns it (``None`` when acados printed nothing)."""
    capture.poll()
    failed = bool(capture.qp_failures)
    text = capture.summary()
    if text is not None:
        log.log(logging.WARNING if failed else logging.INFO, "%s", text)
    return text


class CapturedOutput:
    """What :func:`capture_acados_output` caught; filled when its block ends.

    Attributes
    ----------
    text : str
        Everything printed in the block: first what reached descriptor 1 (C's ``stdout``:
        libacados, the compiler, ``make``), then what Python code wrote to
        :data:`sys.stdout` (e.g. ``acados_template``'s build messages).
    """

    def __init__(self) -> None:
        self.text = ""

    @property
    def lines(self) -> list[str]:
        """The non-empty lines of :attr:`text`, stripped."""
        return [ln.strip() for ln in self.text.splitlines() if ln.strip()]

    def __repr__(self) -> str:
        return f"CapturedOutput({len(self.lines)} lines)"


@contextlib.contextmanager
def capture_acados_output() -> Iterator[CapturedOutput]:
    """Capture what acados prints inside a ``with`` block, e.g. around plain acados calls.

    l4acados' own controllers and builds capture acados' C output already (re-emitted
    through ``logging``). This is for code that calls acados directly (an
    ``AcadosOcpSolver`` built by hand, ``solver.solve()``, ``solver.print_statistics()``)::

        with l4acados.capture_acados_output() as out:
            status = solver.solve()
        print(len(out.lines), "lines from acados")

    What is captured: descriptor 1 (C's ``stdout``, also child processes such as ``make``;
    C's buffered output is flushed on entry and on exit) and Python's :data:`sys.stdout`.
    Nothing of it reaches the terminal; each line is also logged (``DEBUG``, logger
    ``l4acados.acados``). It captures also with :func:`set_verbose` on or
    ``L4ACADOS_VERBOSE=1`` (an explicit request). Blocks nest; descriptor 1 is
    process-wide, so other threads' output in the block is captured too.

    Yields
    ------
    CapturedOutput
        Empty inside the block; ``.text`` / ``.lines`` hold the output after it.
    """
    import io
    import sys

    result = CapturedOutput()
    libc = _libc()

    def flush_c() -> None:
        with contextlib.suppress(Exception):
            if libc is not None:
                libc.fflush(None)

    with contextlib.suppress(Exception):
        sys.stdout.flush()
    flush_c()  # what C buffered before the block goes where it was meant to
    try:
        saved = os.dup(1)
    except OSError:  # no descriptor 1: the block's file serves as one, closed after it
        saved = -1
    buf = io.StringIO()
    with tempfile.TemporaryFile(prefix="l4acados-captured-") as file:
        os.dup2(file.fileno(), 1)
        try:
            with contextlib.redirect_stdout(buf):
                yield result
        finally:
            flush_c()  # what C buffered inside the block lands in the file
            if saved >= 0:
                os.dup2(saved, 1)
                os.close(saved)
            elif file.fileno() != 1:  # (with no descriptor 1 the file may have become it)
                os.close(1)
            file.seek(0)
            c_text = file.read().decode(errors="replace")
            result.text = c_text + buf.getvalue()
            for line in result.lines:
                logger.debug("acados: %s", line)
