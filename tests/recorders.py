"""Recorders for tests: one that keeps every scalar (training curves), one that presses Ctrl-C at a given step;
and a fit interrupted by it and resumed, beside the same fit uninterrupted."""

import signal

import pytest

from fruitsplat.backends import fit


class ListRecorder:
    def __init__(self):
        self.values = {}

    def scalar(self, name, step, value):
        self.values.setdefault(name, []).append(value)


class InterruptAt(ListRecorder):
    """Sends this process SIGINT (Ctrl-C) while step `at` is being recorded."""

    def __init__(self, at):
        super().__init__()
        self.at = at

    def scalar(self, name, step, value):
        super().scalar(name, step, value)
        if name == "train/loss" and step == self.at:
            signal.raise_signal(signal.SIGINT)


def interrupted_and_resumed(make_backend, capture, at, checkpoint):
    """(the fit never interrupted, the fit interrupted by Ctrl-C at step `at` and resumed from `checkpoint`, the
    resumed run's recorder) for backends from `make_backend()`."""
    whole = make_backend()
    fit(whole, capture, progress=False)
    with pytest.raises(KeyboardInterrupt):
        fit(make_backend(), capture, recorder=InterruptAt(at), progress=False, checkpoint=checkpoint)
    resumed, rec = make_backend(), ListRecorder()
    fit(resumed, capture, recorder=rec, resume=checkpoint, progress=False)
    return whole, resumed, rec
