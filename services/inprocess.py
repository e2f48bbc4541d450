"""One world's sim and SLAM called in one process, with no transport: the zero-transport limit of the pipeline.

Same service logic as the processes (``Simulator``, ``SlamService``) and the same message objects, so results match
the lock-step pipeline for a seed; used by the benchmark (``inprocess_steps_per_s``) and by tests of SLAM quality.
"""

from __future__ import annotations

from daslam.agent.world_client import ResetOutcome, StepOutcome
from daslam.shared import messages as msg
from daslam.shared.config import DaslamConfig
from daslam.sim.main import Simulator
from daslam.slam.main import SlamService


class InProcessWorld:
    def __init__(self, cfg: DaslamConfig, with_slam: bool = True):
        self.sim = Simulator(cfg)
        self.slam = SlamService(cfg) if with_slam else None
        self.episode = 0
        self.seq = 0
        self._pending: StepOutcome | None = None

    def reset(self, map_name: str, seed: int, start_index: int = 0, start_pose=None,
              random_start_clearance_m: float | None = None) -> ResetOutcome:
        self.episode += 1
        self.seq = 0
        reply = self.sim.handle_reset(msg.SimReset(episode=self.episode, map=map_name, seed=seed,
                                                   start_index=start_index, start_pose=start_pose,
                                                   random_start_clearance_m=random_start_clearance_m))
        if not reply.ok:
            raise ValueError(reply.error)
        state = None
        if self.slam is not None:
            sreply = self.slam.handle_reset(msg.SlamReset(episode=self.episode, start_pose=reply.start_pose,
                                                          grid=reply.grid, observable=reply.observable,
                                                          frame=reply.frame))
            state = msg.decode(sreply.state, msg.SlamState)
        return ResetOutcome(reply, msg.decode(reply.frame, msg.Frame), state)

    def step(self, v: float, w: float) -> StepOutcome:
        self.seq += 1
        frame, truth = self.sim.step(v, w, self.seq)
        state = self.slam.handle_frame(frame)[0] if self.slam is not None else None
        return StepOutcome(frame, truth, state)

    # the WorldClient interface the env uses: the step computes at send(), gather() hands it over
    def wait_ready(self, timeout_s: float | None = None) -> None:
        pass

    def send(self, v: float, w: float) -> None:
        self._pending = self.step(v, w)

    def gather(self) -> StepOutcome:
        out, self._pending = self._pending, None
        if out is None:
            raise RuntimeError("gather() without a send()")
        return out

    def query_grid(self) -> msg.Grid:
        """The SLAM's current grid, as the service answers ``slam/grid_now``."""
        if self.slam is None:
            raise RuntimeError("query_grid() needs the SLAM (with_slam=True)")
        return self.slam.grid(-1)

    def close(self) -> None:
        self.sim.close()
