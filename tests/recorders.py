"""A Recorder that keeps every scalar, for tests that check training curves."""


class ListRecorder:
    def __init__(self):
        self.values = {}

    def scalar(self, name, step, value):
        self.values.setdefault(name, []).append(value)
