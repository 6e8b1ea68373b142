"""A command line whose reader closes the pipe early (``... | head -1``) ends quietly: no
traceback, nothing on stderr, exit status 141 (128 + SIGPIPE, as a shell reports it)."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

from companion.io.pipes import BROKEN_PIPE_STATUS
from companion.service.command_socket import CommandSocket

TIMEOUT = 30.0


def _closed_early(argv: list[str]) -> subprocess.CompletedProcess:
    """Run ``argv`` with its standard output a pipe this side closes at once."""
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        proc.stdout.close()
        err = proc.stderr.read()
        proc.wait(timeout=TIMEOUT)
    finally:
        proc.kill()
        proc.wait()
    return subprocess.CompletedProcess(argv, proc.returncode, "", err)


def test_companion_command_status_into_a_closed_pipe(tmp_path):
    path = tmp_path / "commands.sock"
    cs = CommandSocket(path)
    stop = threading.Event()

    def serve() -> None:  # the service's side: a status reply of a few lines
        while not stop.is_set():
            cs.receive()
            for _cmd, reply in cs.take():
                reply({"ok": True, "message": "mode hold",
                       "rejected": {f"k{i}": i for i in range(2000)}})  # fmt: skip
            time.sleep(0.01)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        done = _closed_early([sys.executable, "-m", "companion", "command", "--socket",
                              str(path), "status"])  # fmt: skip
    finally:
        stop.set()
        thread.join(timeout=5.0)
        cs.close()
    assert done.returncode == BROKEN_PIPE_STATUS, done.stderr
    assert done.stderr == ""


def test_a_ground_command_into_a_closed_pipe():
    """``ground``'s own entry point, around a subcommand that prints a long table."""
    script = (
        "import sys\n"
        "from companion.ground import cli\n"
        "cli._report = lambda args: print('row\\n' * 100000) or 0\n"
        "sys.exit(cli.main(['report', 'x']))\n"
    )
    done = _closed_early([sys.executable, "-c", script])
    assert done.returncode == BROKEN_PIPE_STATUS, done.stderr
    assert done.stderr == ""
