"""`ReplayCoPlayer`: a recorded player played back kinematically (the paper's human proxy).

    from goalcycle_suite.recording import read_trajectory
    from goalcycle_suite.bots.replay import ReplayCoPlayer

    co_player = ReplayCoPlayer(read_trajectory("runs/ep_0000.mcap"), player=0)

The task does not simulate a kinematic co-player: each step it puts the avatar at
`pose(snapshot, player)`, the recorded pose at `snapshot.step` (the last one once the
recording has ended), zeroes its velocity and lets it collide with nothing. It enters
goals and scores by the task's rules like any player, so in the recorded world its
score follows the recorded player's. `task_kwargs={"coplayer": "replay",
"replay_path": path}` builds the recorded world and this co-player from a file:
`load_replay(params)` reads and checks that file.
"""

from __future__ import annotations

import functools
import os

import numpy as np

from goalcycle_suite.coplayers import CoPlayer
from goalcycle_suite.params import TaskParams


@functools.lru_cache(maxsize=16)
def _read_replay(path: str, mtime_ns: int, size: int):
    # Keyed on the file's identity, so a rewritten recording is read again. Trajectories
    # hold read-only arrays, so one copy can serve every episode that replays it.
    from goalcycle_suite.recording import read_trajectory
    return read_trajectory(path)


def load_replay(params: TaskParams):
    """The recording a "replay" task plays back (`params.replay_path`), checked against
    the task's world and game and its `replay_player`."""
    path = os.path.realpath(params.replay_path)
    try:
        stat = os.stat(path)
    except OSError as error:
        raise ValueError(f"replay_path={params.replay_path!r}: cannot read it ({error})") from error
    trajectory = _read_replay(path, stat.st_mtime_ns, stat.st_size)
    mismatched = [f"{name}: task {getattr(params, name)!r}, recording {getattr(trajectory.params, name)!r}"
                  for name in TaskParams.WORLD_AND_GAME_FIELDS
                  if getattr(params, name) != getattr(trajectory.params, name)]
    if mismatched:
        raise ValueError(f"recording {params.replay_path} was made in another world or game: "
                         + "; ".join(mismatched))
    players = trajectory.positions.shape[1]
    if not 0 <= params.replay_player < players:
        raise ValueError(f"replay_player={params.replay_player} is outside the recording's "
                         f"players [0, {players - 1}]")
    return trajectory


class ReplayCoPlayer(CoPlayer):
    """Replays recorded player `player` of `trajectory` (a `recording.Trajectory`).

    check_world: at each episode start, raise ValueError when the live world's goals are
      not the recorded ones (a replay in another world is meaningless).
    """

    kinematic = True

    def __init__(self, trajectory, player: int = 0, check_world: bool = True):
        positions = np.asarray(trajectory.positions, dtype=float)
        if positions.ndim != 3 or positions.shape[2] != 3 or len(positions) == 0:
            raise ValueError(f"trajectory positions have shape {positions.shape}; expected "
                             "(T+1, players, 3) with T >= 0")
        if not 0 <= int(player) < positions.shape[1]:
            raise ValueError(f"player={player} is outside the recording's players "
                             f"[0, {positions.shape[1] - 1}]")
        self.trajectory = trajectory
        self.player = int(player)
        self.check_world = check_world
        self._positions = np.ascontiguousarray(positions[:, self.player])
        self._yaws = np.asarray(trajectory.yaws, dtype=float)[:, self.player]
        self._positions.setflags(write=False)

    @property
    def num_steps(self) -> int:
        """Steps the recording covers; later steps hold its last pose."""
        return len(self._positions) - 1

    def initialize_episode(self, snapshot, player, random_state) -> None:
        if not self.check_world:
            return
        recorded = np.asarray(self.trajectory.goal_positions, dtype=float)
        live = np.asarray(snapshot.goal_positions, dtype=float)
        if recorded.shape != live.shape or not np.allclose(recorded, live, atol=1e-6):
            raise ValueError(
                f"ReplayCoPlayer: the live world's goals are not those of the recording "
                f"{getattr(self.trajectory, 'path', '')!s}; rebuild its world with "
                "sample_layout(trajectory.params, np.random.default_rng(list("
                "trajectory.episode_seed)), players) or pass check_world=False")

    def pose(self, snapshot, player) -> tuple[np.ndarray, float]:
        index = min(max(int(snapshot.step), 0), len(self._positions) - 1)
        return self._positions[index].copy(), float(self._yaws[index])

    def act(self, snapshot, player) -> np.ndarray:
        return np.zeros(5)
