"""The benches' one way to run episodes on the mock: a fresh simulated world, an engine, the hardware.

with mock_episodes(cfg, runs_dir, stand_in=SleepingStandIn()) as episodes:
    result = episodes.run(5.0)
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from app.config import Config
from app.runtime.episode import EpisodeResult, EpisodeRunner, Hardware, connect_hardware
from app.runtime.session import EngineStandIn, SimWorld, build_engine
from app.servo.interfaces import ServoArm


@dataclass
class MockEpisodes:
    cfg: Config  # the world's config: the mock's ports
    world: SimWorld
    engine: object
    parameters: dict
    hw: Hardware
    runs_dir: Path
    closed: bool = False

    def run(self, seconds: float, instruction: str = "press the button", **runner) -> EpisodeResult:
        return EpisodeRunner(self.cfg, self.engine, self.hw, instruction, self.runs_dir, self.parameters,
                             **runner).run(seconds)  # fmt: skip

    def close(self) -> None:
        """The engine, then the hardware (the controller process brings the arm to rest); the world stays up."""
        if not self.closed:
            self.closed = True
            try:
                self.engine.close()
            finally:
                self.hw.close()


@contextlib.contextmanager
def mock_episodes(cfg: Config, runs_dir: Path, loaded=None, stand_in: EngineStandIn | None = None,
                  arm: Callable[[Config], ServoArm] | None = None,
                  mock_realtime_priority: int = 0) -> Iterator[MockEpisodes]:  # fmt: skip
    """``loaded`` policy or ``stand_in`` engine; ``arm(world_cfg)`` connects the arm in place of the controller
    process (the servo bench's baseline)."""
    with SimWorld(cfg, mock_realtime_priority=mock_realtime_priority) as world:
        run_cfg = world.config()
        engine, parameters = build_engine(run_cfg, loaded, stand_in, log=lambda *_: None)
        try:
            hw = connect_hardware(run_cfg, SimWorld.synthetic_factory, arm(run_cfg) if arm is not None else None)
        except BaseException:
            engine.close()
            raise
        episodes = MockEpisodes(run_cfg, world, engine, parameters, hw, Path(runs_dir))
        try:
            yield episodes
        finally:
            episodes.close()
