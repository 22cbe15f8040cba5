"""A stop signal sets the stop event once and ignores the rest (a second handler inside Event.set would deadlock)."""

from __future__ import annotations

import os
import signal
import threading

from agents.node.endings import stop_on_signals


def test_the_first_signal_sets_stop_and_the_next_are_ignored() -> None:
    stop = threading.Event()
    previous = stop_on_signals(stop, (signal.SIGUSR1, signal.SIGUSR2))
    try:
        os.kill(os.getpid(), signal.SIGUSR1)
        assert stop.is_set()
        assert signal.getsignal(signal.SIGUSR1) == signal.SIG_IGN == signal.getsignal(signal.SIGUSR2)
        os.kill(os.getpid(), signal.SIGUSR2)  # ignored: the default action would end the process
        os.kill(os.getpid(), signal.SIGUSR1)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    assert signal.getsignal(signal.SIGUSR1) == previous[signal.SIGUSR1]


def test_the_signal_that_stopped_it_is_recorded_once() -> None:
    stop, got = threading.Event(), []
    previous = stop_on_signals(stop, (signal.SIGUSR1, signal.SIGUSR2), got)
    try:
        os.kill(os.getpid(), signal.SIGUSR2)
        os.kill(os.getpid(), signal.SIGUSR1)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    assert stop.is_set() and got == [signal.SIGUSR2]
