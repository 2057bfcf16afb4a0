"""Policies for closed-loop tests."""


class WeavingPolicy:
    """Steers `steer` to one side, then the other, for `ticks` ticks each: a driver that cannot
    hold a lane."""

    name, renders = "weaving", False

    def __init__(self, steer: float = 0.25, ticks: int = 15):
        self.steer_by, self.ticks, self.tick = steer, ticks, 0

    def steer(self, frame) -> float:
        self.tick += 1
        return self.steer_by if (self.tick // self.ticks) % 2 else -self.steer_by
