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
    """SIGTERM's default action and Python's SIGINT handler, as an interactive or batch
    start gives them (a test runner started as a background job has SIGINT ignored)."""
    old = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGTERM, old)
    signal.signal(signal.SIGINT, old_int)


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


def _signal_self(signum):
    os.kill(os.getpid(), signum)
    time.sleep(0.05)  # a Python handler runs at the next bytecode


def test_deferred_stop_replays_to_the_handler_it_displaced(sigterm_default):
    got = []

    def own(signum, frame):
        got.append(signum)

    old = signal.signal(signal.SIGINT, own)
    try:
        with stopsignals.DeferredStop() as req:
            _signal_self(signal.SIGINT)
            _signal_self(signal.SIGINT)  # later ones, of either signal, are ignored
            _signal_self(signal.SIGTERM)  # (its default action would end the process)
            assert got == [] and req.signum == signal.SIGINT
        assert got == [signal.SIGINT]  # once, at the end of the context
        assert signal.getsignal(signal.SIGINT) is own
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    finally:
        signal.signal(signal.SIGINT, old)


def test_deferred_stop_gives_python_and_install_sigterm_their_keyboardinterrupt(sigterm_default):
    with pytest.raises(KeyboardInterrupt):
        with stopsignals.DeferredStop():
            _signal_self(signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    prev = stopsignals.install_sigterm()
    try:
        with pytest.raises(KeyboardInterrupt):
            with stopsignals.DeferredStop():
                _signal_self(signal.SIGTERM)
                assert not stopsignals.terminated()
        assert stopsignals.terminated()  # so cli.main ends with 143
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN  # later ones ignored
    finally:
        stopsignals.restore_sigterm(prev)


def test_deferred_stop_without_a_signal_or_with_an_exception_delivers_nothing(sigterm_default):
    with stopsignals.DeferredStop() as req:
        pass
    assert not req.requested
    with pytest.raises(ValueError):
        with stopsignals.DeferredStop() as req:
            _signal_self(signal.SIGINT)
            raise ValueError("the run failed")
    assert req.requested  # held, and not raised over the run's own error
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_deferred_stop_leaves_ignored_signals_and_other_threads_alone(sigterm_default):
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    with stopsignals.DeferredStop() as req:
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
        _signal_self(signal.SIGTERM)
    assert not req.requested
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    seen = []

    def in_thread():
        with stopsignals.DeferredStop():
            seen.append(signal.getsignal(signal.SIGINT))

    t = threading.Thread(target=in_thread)
    t.start()
    t.join()
    assert seen == [signal.default_int_handler]


def test_deferred_stop_under_sigterms_default_action_ends_the_process_at_the_end():
    """SIG_DFL: the process ends with SIGTERM when the context ends, not before."""
    import subprocess
    import sys

    code = ("import os, signal, sys, time\n"
            "from hopperjam.stopsignals import DeferredStop\n"
            "signal.signal(signal.SIGTERM, signal.SIG_DFL)\n"
            "with DeferredStop():\n"
            "    os.kill(os.getpid(), signal.SIGTERM); time.sleep(0.05)\n"
            "    print('held', flush=True)\n"
            "print('not reached', flush=True)\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == -signal.SIGTERM
    assert p.stdout == "held\n"


def test_deferred_stop_a_second_ctrl_c_a_second_later_is_delivered_at_once(sigterm_default):
    """Ctrl-C pressed again (1 s or more after the first) is not held: KeyboardInterrupt
    at once, inside the context (the run's commit is skipped), handlers restored and
    nothing delivered again at the end; a repeat within the second is held (above)."""
    with pytest.raises(KeyboardInterrupt):
        with stopsignals.DeferredStop() as req:
            _signal_self(signal.SIGINT)
            time.sleep(stopsignals.FORCE_AFTER_S + 0.1)  # held: no exception yet
            assert req.requested and not req.forced
            _signal_self(signal.SIGINT)
            time.sleep(1.0)
            raise AssertionError("not delivered")  # pragma: no cover
    assert req.forced and signal.getsignal(signal.SIGINT) is signal.default_int_handler
    # after a SIGTERM too (the run waits for its check; Ctrl-C then forces it)
    prev = stopsignals.install_sigterm()
    try:
        with pytest.raises(KeyboardInterrupt):
            with stopsignals.DeferredStop() as req:
                _signal_self(signal.SIGTERM)
                _signal_self(signal.SIGTERM)  # ignored
                time.sleep(stopsignals.FORCE_AFTER_S + 0.1)
                _signal_self(signal.SIGINT)
                time.sleep(1.0)
        assert req.forced and req.signum == signal.SIGTERM
        assert stopsignals.terminated()  # the first signal's delivery: status 143
    finally:
        stopsignals.restore_sigterm(prev)


@pytest.mark.parametrize("where", ["parse", "imports"])
def test_an_interrupt_while_the_command_starts_is_one_line(sigterm_default, monkeypatch,
                                                           capsys, where):
    """A Ctrl-C or SIGTERM during the start-up (argument parsing, then the imports of
    _dispatch, numba's among them: about half a second) is one line and status 130, not
    a traceback (it was one, and SIGTERM there ended the process by the signal)."""
    import sys
    import types

    class Boom(types.ModuleType):
        def __getattr__(self, name):
            raise KeyboardInterrupt

    if where == "parse":
        monkeypatch.setattr(cli, "build_parser", lambda: Boom("p").parser)
    else:  # `from ..engines.cpu import SimulationError` is interrupted
        monkeypatch.setitem(sys.modules, "hopperjam.engines.cpu", Boom("hopperjam.engines.cpu"))
    assert cli.main(["config-docs"]) == 130
    assert capsys.readouterr().err == f"{cli._INTERRUPTED_EARLY}\n"


def test_a_second_interrupt_while_the_command_stops_is_one_line(sigterm_default, monkeypatch):
    """A Ctrl-C during the clean-up of the first (here: while the first's message is
    written) is one more line and status 130; it was a traceback, and the process died
    by SIGINT (a caller saw the wait status -2)."""
    import io
    import sys

    class SignalOnFirstWrite(io.StringIO):
        sent = False

        def write(self, text):
            if not self.sent:
                self.sent = True
                _signal_self(signal.SIGINT)  # the second Ctrl-C
            return super().write(text)

    def interrupted(args):  # a command whose run is stopped by Ctrl-C
        _signal_self(signal.SIGINT)
        return 0

    err = SignalOnFirstWrite()
    monkeypatch.setattr(cli.config_docs, "cmd_config_docs", interrupted)
    monkeypatch.setattr(sys, "stderr", err)
    assert cli.main(["config-docs"]) == 130
    assert err.getvalue() == f"{cli._INTERRUPTED_AGAIN}\n"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
