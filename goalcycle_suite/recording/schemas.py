"""What a GoalCycle3D recording holds: topics, schemas and metadata names.

One MCAP file is one episode. Every message's log and publish time is the simulation
time of the state it shows (step * CONTROL_TIMESTEP, in nanoseconds, the episode
starting at 0), so Foxglove plays a recording at real speed. Topics:

  /world  foxglove.SceneUpdate, once at t = 0: the static world in frame "world"
          (z up): terrain, barrier, pillars, logs, goals; lifetime 0 (forever). It has
          its own topic so that Foxglove, which shows the last message of each topic
          before a seek, keeps the world on screen after seeking.
  /scene  foxglove.SceneUpdate, every step: the avatars (spheres coloured by role, a
          heading arrow, a score text above; hidden ones faded and marked "(hidden)").
  /tf     foxglove.FrameTransforms, every step: world -> player_<i> (yaw about z).
  /lidar  foxglove.PointCloud, every step: the focal player's ray hits, in the focal
          avatar's frame (the cloud's pose is the avatar's pose), coloured by class.
  /step   JSON (jsonschema "goalcycle.Step"), every step: the game state (below).

Only in recordings whose caller handed the recorder beliefs (an agent's; see
goalcycle_suite.recording.belief), at the time of the state the belief acted on:

  /belief/attention  foxglove.SceneUpdate: the believed co-player position, a yellow
          sphere in frame "world" (beside the true co-player of /scene), a line to the
          nearest visible co-player and a text with the distance; deleted while the
          belief has no position.
  /belief/policy     JSON (jsonschema "goalcycle.BeliefPolicy"): mean action, value,
          believed co-player position and its distance to the nearest visible co-player.
  /belief/neurons    JSON (jsonschema "goalcycle.BeliefNeurons"): named belief units'
          activations (e.g. the neural probe's social neurons), {"activations": {...}}.

Metadata records: "goalcycle.episode" (written first: seed, TaskParams, orders, ...)
and "goalcycle.episode_end" (written when the file is closed: steps, why, final scores).
"""

from __future__ import annotations

import functools
import json

from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.descriptor_pb2 import FileDescriptorSet

FORMAT = "goalcycle_suite.recording"
FORMAT_VERSION = 1
PROFILE = ""  # no ROS profile: Foxglove's own schemas

WORLD_FRAME = "world"
TOPIC_WORLD = "/world"
TOPIC_SCENE = "/scene"
TOPIC_TF = "/tf"
TOPIC_LIDAR = "/lidar"
TOPIC_STEP = "/step"
TOPIC_BELIEF_ATTENTION = "/belief/attention"
TOPIC_BELIEF_POLICY = "/belief/policy"
TOPIC_BELIEF_NEURONS = "/belief/neurons"
BELIEF_ENTITY = "belief_coplayer"
BELIEF_RGBA = (1.0, 0.85, 0.1, 0.6)  # the believed co-player: translucent yellow

METADATA_EPISODE = "goalcycle.episode"
METADATA_END = "goalcycle.episode_end"

PROTOBUF_TOPICS = {
    TOPIC_WORLD: SceneUpdate,
    TOPIC_SCENE: SceneUpdate,
    TOPIC_TF: FrameTransforms,
    TOPIC_LIDAR: PointCloud,
}

# The colours the points of LIDAR channels 0-4 (hit classes: goalcycle_suite.arenas.
# goalcycle_arena.CLASS_VERTICAL .. CLASS_TERRAIN) are drawn in (RGBA 0-255).
LIDAR_CLASS_RGBA = (
    (150, 110, 75, 255),   # vertical obstacle (pillar): brown
    (240, 160, 40, 255),   # horizontal obstacle (log): orange
    (255, 0, 255, 255),    # goal: magenta (the goal's own colour is in channels 6-8)
    (255, 255, 255, 255),  # avatar: white
    (90, 200, 90, 255),    # terrain: green
)

STEP_SCHEMA = {
    "title": "goalcycle.Step",
    "description": "One GoalCycle3D control step: the state after it and what led to it. "
                   "Per-player arrays are indexed by player (0 = focal).",
    "type": "object",
    "properties": {
        "step": {"type": "integer", "description": "control steps since the episode began"},
        "reward": {"type": "number", "description": "the focal player's reward for this step"},
        "rewards": {"type": "array", "items": {"type": "number"},
                    "description": "each player's reward for this step (score differences)"},
        "scores": {"type": "array", "items": {"type": "number"}},
        "action": {"type": ["array", "null"], "items": {"type": "number"},
                   "description": "the focal action that led here (null at step 0)"},
        "visible": {"type": "array", "items": {"type": "boolean"},
                    "description": "false while a player is dropped out"},
        "crouched": {"type": "array", "items": {"type": "boolean"}},
        "last_goal": {"type": "array", "items": {"type": ["integer", "null"]}},
        "goal_entered": {"type": ["integer", "null"],
                         "description": "the goal the focal player entered this step"},
        "goals_entered": {"type": "array", "items": {"type": ["integer", "null"]},
                          "description": "the goal each player entered this step"},
    },
    "required": ["step", "reward", "scores", "visible", "last_goal", "goal_entered"],
}


_NUMBER_OR_NULL = {"type": ["number", "null"]}

BELIEF_POLICY_SCHEMA = {
    "title": "goalcycle.BeliefPolicy",
    "description": "The focal agent's belief in one state (the state its action was chosen "
                   "in): what its policy, critic and attention head make of it.",
    "type": "object",
    "properties": {
        "step": {"type": "integer", "description": "the state the belief acted on"},
        "mean_action": {"type": ["array", "null"], "items": {"type": "number"},
                        "description": "the policy's mean action (forward, strafe_left, "
                                       "turn_left, look_up, jump), in [-1, 1]"},
        "value": {**_NUMBER_OR_NULL, "description": "the value estimate"},
        "coplayer_position": {"type": ["array", "null"], "items": {"type": "number"},
                              "description": "the believed co-player position (x, y, z), "
                                             "world frame, metres"},
        "coplayer_error": {**_NUMBER_OR_NULL,
                           "description": "metres from the believed position to the nearest "
                                          "visible co-player (null: none visible)"},
    },
    "required": ["step", "mean_action", "value", "coplayer_position", "coplayer_error"],
}


def belief_neurons_schema(names) -> dict:
    """The jsonschema of /belief/neurons for an episode whose beliefs name `names`."""
    return {
        "title": "goalcycle.BeliefNeurons",
        "description": "Activations of named belief units in the state the belief acted on.",
        "type": "object",
        "properties": {
            "step": {"type": "integer"},
            "activations": {"type": "object",
                            "properties": {name: {"type": "number"} for name in names},
                            "required": list(names), "additionalProperties": False},
        },
        "required": ["step", "activations"],
    }


@functools.lru_cache(maxsize=None)
def file_descriptor_set(message_class) -> bytes:
    """The serialized FileDescriptorSet of a message type and its imports (MCAP's
    "protobuf" schema encoding), dependencies first."""
    files = FileDescriptorSet()
    seen: set[str] = set()

    def add(file_descriptor) -> None:
        if file_descriptor.name in seen:
            return
        seen.add(file_descriptor.name)
        for dependency in file_descriptor.dependencies:
            add(dependency)
        file_descriptor.CopyToProto(files.file.add())

    add(message_class.DESCRIPTOR.file)
    return files.SerializeToString()


def step_schema_bytes() -> bytes:
    return json.dumps(STEP_SCHEMA, separators=(",", ":")).encode()
