"""One persistent JAX compilation cache for every ``jaxleaf`` process the tests start.

The CLI tests (test_cli, test_outputs, test_resume) run the real ``jaxleaf`` process; each one
compiles its step programs unless an earlier process of the same test session compiled the same
programs into this directory (a fresh temporary directory per pytest process, removed at its
exit: the user's own cache, ``~/.cache/jaxleaf``, is never touched).
"""

import atexit
import os
import shutil
import tempfile

CACHE_DIR = tempfile.mkdtemp(prefix="jaxleaf-test-cache-")
atexit.register(shutil.rmtree, CACHE_DIR, ignore_errors=True)


def live_ctrl_c():
    """``preexec_fn`` for a subprocess that a test interrupts with SIGINT: Ctrl-C live in the
    child, as in a terminal. An ignored SIGINT is inherited across exec, and a shell without job
    control starts background commands (``make test &``, ``nohup ... &``) with SIGINT ignored:
    the Ctrl-C tests of such a run failed (found: no test changes the handler or the signal mask,
    checked per test; the background launch alone gives ``SIG_IGN``)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def process_env(**extra) -> dict:
    """The environment for a ``jaxleaf`` subprocess: this session's cache, unbuffered output."""
    return dict(os.environ, JAXLEAF_CACHE_DIR=CACHE_DIR, PYTHONUNBUFFERED="1", **extra)
