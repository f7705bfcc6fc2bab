"""The bridge's ``Backend`` protocol: what it needs of a robot, simulated or real (DESIGN §4).

Every backend hands the bridge frames (:class:`Frame`: camera, odometry, contact onsets) and
says its name (the liveliness kind ``alive/bridge/<name>``). How time passes is what tells the
two kinds apart, and the bridge picks its loops by that, never by a backend's name:

- a :class:`SteppedBackend` (``sim``) lets the bridge drive its clock: one ``step`` per model step
  (lockstep or real time), ``reset`` teleports the robot (``bridge/reset``) and ``kidnap`` carries
  it elsewhere mid-run (``bridge/kidnap``);
- a :class:`StreamingBackend` (``ros2``) runs on its own clock: the robot's topics come in through
  ``subscriptions`` and velocity commands go out as the payloads ``command`` encodes; it says
  whether the robot is lifted (``kidnapped``) and its latest ``battery`` and ``dock`` status.

No Zenoh here: the bridge declares what a backend asks for.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

from aifnav.protocol import Battery, Dock, Proximity, Scan
from services.robot_bridge.frame import Frame


@runtime_checkable
class Backend(Protocol):
    name: str
    collisions: int  # contact onsets since the backend started

    def frame(self) -> Frame | None:
        """The newest frame, its ``collision`` true when a contact began since the previous
        frame; None while the robot has not produced one yet."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class SteppedBackend(Backend, Protocol):
    def step(self, v: float, w: float, dt: float) -> Frame:
        """Advance ``dt`` seconds under command (v, w) and return the frame at the end."""
        ...

    def reset(self, pose: tuple[float, float, float], variant: str | None = None,
              seed: int | None = None) -> Frame:
        """Teleport to ``pose`` (in room ``variant``), the sim's noise drawn from ``seed``
        (None: going on with its generator); raises ValueError for a bad pose."""
        ...

    def kidnap(self, pose: tuple[float, float, float]) -> Frame:
        """Lift the robot and put it down at ``pose`` mid-run, as a person would: the run's
        odometry and counts go on, the base's backup limit holds at once (it has travelled no
        path it may back along); raises ValueError for a bad pose."""
        ...


@runtime_checkable
class StreamingBackend(Backend, Protocol):
    errors: int  # malformed messages from the robot
    distro: str  # the robot's ROS 2 distribution ("humble" | "jazzy"): CDR layout, type hashes
    kidnapped: bool  # the robot says it is lifted off the floor (the Create 3's /kidnap_status)
    battery: Battery | None  # its latest battery status (None: none heard)
    dock: Dock | None  # its latest dock status (None: none heard)

    def subscriptions(self) -> dict[str, Callable[[bytes], None]]:
        """Robot topic (ROS name) → handler of its payloads; handlers raise ProtocolError."""
        ...

    def topic_types(self) -> dict[str, str]:
        """Robot topic → its ROS type (``pkg/msg/Name``), for transports whose keys name it."""
        ...

    @property
    def cmd_type(self) -> str:
        """ROS type of the ``cmd_vel`` payloads ``command`` encodes."""
        ...

    def set_cmd_type(self, msgtype: str) -> None:
        """Encode ``msgtype`` from now on (the type the robot's subscriber declares); raises
        ValueError for a type the backend cannot encode."""
        ...

    def command(self, v: float, w: float) -> bytes:
        """The payload that commands velocity (v, w) on the robot's ``cmd_vel``."""
        ...

    def latest_scan(self) -> tuple[Scan | None, float]:
        """The latest LiDAR scan in the base frame (None: none yet) and its age, s."""
        ...

    def latest_proximity(self) -> tuple[Proximity | None, float]:
        """The latest IR obstacle readings (None: none yet) and their age, s."""
        ...
