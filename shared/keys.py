"""Key expressions of ARCHITECTURE.md, all under `fleet/<fleet name>/` on the fleet network
and `mocap/<fleet name>/` on the mocap network."""

from __future__ import annotations


class Keys:
    """Key expressions for one fleet."""

    def __init__(self, fleet_name: str):
        self.prefix = f"fleet/{fleet_name}"
        self.mocap_prefix = f"mocap/{fleet_name}"

    # fleet network
    @property
    def ref(self) -> str:
        return f"{self.prefix}/ref"

    def est(self, robot: int | str) -> str:
        return f"{self.prefix}/est/{robot}"

    def sense(self, robot: int | str) -> str:
        return f"{self.prefix}/sense/{robot}"

    def cmd(self, robot: int | str) -> str:
        return f"{self.prefix}/cmd/{robot}"

    @property
    def formation(self) -> str:
        return f"{self.prefix}/formation"

    @property
    def formation_set(self) -> str:
        """Queryable of the leader: formation change requests (and `get` of the current one)."""
        return f"{self.prefix}/formation/set"

    @property
    def formation_current(self) -> str:
        """Queryable of the leader: the current formation, for late joiners."""
        return f"{self.prefix}/formation/current"

    def alive(self, role: str, robot: int | str) -> str:
        return f"{self.prefix}/alive/{role}/{robot}"

    @property
    def estop(self) -> str:
        return f"{self.prefix}/estop"

    @property
    def estop_state(self) -> str:
        """Queryable of the leader: the latched estop state (for late joiners and the CLI)."""
        return f"{self.prefix}/estop/state"

    @property
    def clock(self) -> str:
        """Lockstep only: the world's step counter."""
        return f"{self.prefix}/clock"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    # mocap network
    @property
    def frames(self) -> str:
        return f"{self.mocap_prefix}/frames"

    @property
    def truth(self) -> str:
        return f"{self.mocap_prefix}/truth"

    @staticmethod
    def last_segment(key: str) -> str:
        return str(key).rsplit("/", 1)[-1]
