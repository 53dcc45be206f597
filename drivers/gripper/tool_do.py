"""A simple gripper switched by one of the Nova's tool digital outputs (closed when on)."""

from __future__ import annotations


class ToolDoGripper:
    def __init__(self, arm, index: int):
        self.arm, self.index = arm, index

    def move(self, position: float, speed: float | None = None, force: float | None = None) -> None:
        self.arm.tool_do(self.index, position < 0.5)

    def close(self) -> None:
        pass
