"""MCAP recordings of GoalCycle3D episodes, with Foxglove's standard schemas.

`RecordingEnvironment(env, "runs/ep_{episode:04d}.mcap")` records every episode of a
suite environment to its own file; `read_trajectory(path)` reads one back as arrays;
`goalcycle_suite.bots.replay.ReplayCoPlayer` replays a recorded player;
`RecordingEnvironment.record_belief(Belief(...))` adds an agent's belief in a state
(read back as `Trajectory.beliefs`). Topics and metadata are described in
`goalcycle_suite.recording.schemas`.
"""

from goalcycle_suite.recording.belief import Belief, BeliefTrack
from goalcycle_suite.recording.reader import RecordingError, Trajectory, read_trajectory
from goalcycle_suite.recording.recorder import RecordingEnvironment

__all__ = ["Belief", "BeliefTrack", "RecordingEnvironment", "RecordingError", "Trajectory",
           "read_trajectory"]
