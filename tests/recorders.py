"""Recorders for tests: one that keeps every scalar (training curves), one that presses Ctrl-C at a given step."""

import signal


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
