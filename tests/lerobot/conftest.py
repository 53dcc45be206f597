"""One fresh Python process that asks LeRobot what it discovers of the two plugins (the tests that only query it
read its output): LeRobot's own registry and factories, as `lerobot-record` and `lerobot-teleoperate` use them."""

import subprocess
import sys

import pytest

QUERY = """
import contextlib, pathlib, sys
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
from lerobot.robots.config import RobotConfig
from lerobot.robots.utils import make_robot_from_config
r = make_robot_from_config(RobotConfig.get_choice_class('dobot_nova2')(calibration_dir=pathlib.Path(sys.argv[1])))
print('robot:', type(r).__module__, type(r).__name__, sorted(r.action_features))
from lerobot.teleoperators.config import TeleoperatorConfig
from lerobot.teleoperators.utils import make_teleoperator_from_config
t = make_teleoperator_from_config(TeleoperatorConfig.get_choice_class('nova2_drag')())
print('teleoperator:', type(t).__module__, type(t).__name__, list(t.action_features))
from lerobot.scripts import lerobot_teleoperate
sys.argv = ['lerobot-teleoperate', '--help']
with contextlib.suppress(SystemExit):
    lerobot_teleoperate.main()
"""


@pytest.fixture(scope="session")
def lerobot_discovery(tmp_path_factory) -> str:
    """What the query prints: the robot and teleoperator LeRobot built, then `lerobot-teleoperate --help`."""
    here = tmp_path_factory.mktemp("lerobot-discovery")
    out = subprocess.run([sys.executable, "-c", QUERY, str(here)], capture_output=True, text=True, timeout=120,
                         cwd=here)  # fmt: skip
    assert out.returncode == 0, out.stderr
    return out.stdout
