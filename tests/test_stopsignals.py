"""hopperjam.stopsignals: a command's first SIGTERM is a KeyboardInterrupt, later ones are
ignored, and an inherited SIG_IGN or a handler of the caller's own is left alone."""
import os
import signal
import threading
import time

import pytest

from hopperjam import cli, stopsignals


@pytest.fixture
def sigterm_default():
    old = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    yield
    signal.signal(signal.SIGTERM, old)


def test_first_sigterm_raises_then_ignored(sigterm_default):
    prev = stopsignals.install_sigterm()
    assert prev is signal.SIG_DFL and not stopsignals.terminated()
    with pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(1.0)  # the handler runs at the next bytecode
    assert stopsignals.terminated()
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
    os.kill(os.getpid(), signal.SIGTERM)  # ignored: nothing raised, the process lives
    time.sleep(0.05)
    stopsignals.restore_sigterm(prev)
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL


def test_inherited_ignore_and_own_handler_are_kept(sigterm_default):
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    assert stopsignals.install_sigterm() is None
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN

    def own(signum, frame):
        pass

    signal.signal(signal.SIGTERM, own)
    assert stopsignals.install_sigterm() is None
    assert signal.getsignal(signal.SIGTERM) is own


def test_not_installed_outside_the_main_thread(sigterm_default):
    got = []
    t = threading.Thread(target=lambda: got.append(stopsignals.install_sigterm()))
    t.start()
    t.join()
    assert got == [None] and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL


def test_cli_main_status_143_after_sigterm_and_handler_restored(sigterm_default, monkeypatch,
                                                                 capsys):
    """cli.main: a command that SIGTERM stopped (its clean-up returned 130, as after
    Ctrl-C) ends with 143; SIGTERM's handler is the caller's again after main."""
    def command(args):
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5.0)
        except KeyboardInterrupt:
            print("hopperjam: interrupted", file=cli.sys.stderr)
            return 130
        return 0

    monkeypatch.setattr(cli, "_run_command", command)
    assert cli.main(["show", "nowhere"]) == 143
    assert capsys.readouterr().err == "hopperjam: interrupted\n"
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    # without a SIGTERM, 130 (Ctrl-C) stays 130
    monkeypatch.setattr(cli, "_run_command", lambda args: 130)
    assert cli.main(["show", "nowhere"]) == 130
