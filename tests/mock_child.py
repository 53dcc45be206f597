"""The mock controller in its own process, read with MockController's own method names.

A test that streams to the mock and judges the motion keeps it out of the test's process: a pause of that process
(a full garbage collection of the suite's heap holds its GIL for up to 0.26 s) would stall an in-process mock's
simulated arm and replies, which the real controller never does, and the servo loop would see a gap.
"""

from drivers.mock.process import MockProcess


class MockInChild(MockProcess):
    def snapshot(self, commands: int = 50) -> dict:
        return self.call("snapshot", commands)

    def arrivals(self, name: str = "servoj", since_ns: int = 0) -> list[int]:
        return self.call("arrivals", name, since_ns)

    def alarms(self) -> list[dict]:
        return self.call("alarms")
