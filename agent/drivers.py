"""Robot drivers: where an agent's velocity command goes besides cmd/<robot>.

`sim` (default): the command on cmd/<robot> is all there is (the sim world reads it).
Other drivers (ros2) are selected per robot in the fleet file (`driver = "ros2"`).
"""

from __future__ import annotations

from shared.bus import Bus
from shared.fleetfile import FleetFile
from shared.messages import Command


class Driver:
    """Sends the applied command to the robot. `send` is called once per control tick."""

    def send(self, cmd: Command) -> None:  # pragma: no cover - trivial
        pass

    def stop(self) -> None:
        """Called when the agent stops: the robot must end up commanded to zero."""


def make_driver(fleet: FleetFile, robot_id: int, bus: Bus) -> Driver:
    robot = fleet.robot(robot_id)
    if robot.driver == "sim":
        return Driver()
    raise ValueError(f"robots[id={robot_id}].driver = {robot.driver!r}: not available yet")
