"""Physical sizes and rates shared by the world generator, the avatar and the bots.

The paper gives the world's sizes but not the avatar's. These are chosen so that a
standing avatar cannot climb a lying log without jumping, cannot jump over a pillar or
a raised log, and passes under a raised log only when crouched (tests/suite/test_avatar.py).
"""

# Control and physics clocks: 30 agent steps per second, 4 physics substeps each.
CONTROL_TIMESTEP = 1.0 / 30.0
PHYSICS_TIMESTEP = 1.0 / 120.0

# Avatar: a frictionless sphere; crouching shrinks it.
AVATAR_RADIUS = 0.5
CROUCH_RADIUS = 0.25
AVATAR_MASS = 60.0
MAX_SPEED = 6.2            # m/s, ground speed at full forward (or strafe) action
SPEED_TIME_CONSTANT = 0.3  # s, velocity decays as exp(-t / tau) once the input stops
MAX_DRIVE_ACCEL = 12.0     # m/s^2, cap on the drive force per unit mass
MAX_TURN_RATE = 3.141592653589793   # rad/s at full turn action
MAX_LOOK_RATE = 1.5707963267948966  # rad/s at full look action
MAX_PITCH = 1.0471975511965976      # rad, look up/down limit (60 degrees)
JUMP_SPEED = 5.5           # m/s upward on a jump: the sphere's centre rises ~1.5 m
ACTION_THRESHOLD = 0.5     # |action[4]| above this jumps (+) or crouches (-)
# The action's five dimensions, in order (goalcycle_suite.avatar.ACTION_NAMES;
# here, without MuJoCo, for the agent's learner diagnostics too).
ACTION_NAMES = ("forward", "strafe_left", "turn_left", "look_up", "jump")

# Obstacles.
PILLAR_HEIGHT = 6.0        # above the terrain: far beyond a jump
PILLAR_BURY = 1.0          # below the terrain, so bumps never open a gap
PILLAR_DIAMETER_RANGE = (0.75, 2.25)
LOG_LENGTH = 16.0
LOG_RADIUS = 0.5           # a lying log's top is 1 m up: as high as a standing avatar
RAISED_LOG_CLEARANCE = 0.7  # gap under a raised log: crouched (0.5 m) fits, standing (1 m) does not
RAISED_LOG_RADIUS = 1.0    # thick enough that a jump (centre up to 2.04 m) cannot roll over it
RAISED_LOG_FRACTION = 0.2  # "a minority" of the logs are raised
VERTICAL_MAX_SLOPE_DEG = 10.0
HORIZONTAL_MAX_SLOPE_DEG = 30.0

# Goals: 8 colours, drawn without replacement (RGB in [0, 1]).
GOAL_PALETTE = (
    (0.90, 0.10, 0.10),  # red
    (0.10, 0.75, 0.10),  # green
    (0.15, 0.30, 0.95),  # blue
    (0.95, 0.85, 0.10),  # yellow
    (0.85, 0.15, 0.85),  # magenta
    (0.10, 0.85, 0.85),  # cyan
    (0.98, 0.55, 0.05),  # orange
    (0.95, 0.95, 0.95),  # white
)
GOAL_PALETTE_NAMES = ("red", "green", "blue", "yellow", "magenta", "cyan", "orange", "white")

# Sensors.
LIDAR_ROWS = 14            # altitude, -90 .. +90 degrees
LIDAR_COLS = 14            # azimuth, counter-clockwise from forward over 360 degrees
LIDAR_CHANNELS = 9
VIEW_DISTANCE = 128.0
# What other players' LIDARs see of an avatar: a vertical cylinder centred on its body
# (goalcycle_suite.avatar), sized by the ray grid, not by the 1 m collision sphere. Rows
# lie at +-6.9 degrees about the horizontal and columns 25.7 degrees apart, so a sphere
# of radius 0.5 m drops out of the +6.9 degree row beyond 4.1 m (where the -6.9 degree
# row meets flat ground) and falls between columns most of the time beyond 2 m. The
# cylinder's top, 1 m above the centre, stays in the +6.9 degree row out to
# 1 / tan(6.9 deg) = 8.2 m; its 0.7 m radius covers a column at every bearing up to
# 0.7 / sin(12.9 deg) = 3.1 m, half of them at 6.2 m (2 asin(0.7 / d) / 25.7 deg). A
# crouched avatar's silhouette shrinks with its sphere (to 0.35 m by 0.5 m). Touching
# spheres on flat ground keep their centres at least 0.71 m apart horizontally (0.5 m
# when both crouch), so no player's centre is inside another's silhouette there.
SILHOUETTE_RADIUS = 0.7
SILHOUETTE_HALF_HEIGHT = 1.0

# Terrain heightfield resolution (metres between samples).
TERRAIN_CELL = 0.5
BARRIER_HEIGHT = 8.0
BARRIER_THICKNESS = 0.5


def log_radius(raised: bool) -> float:
    return RAISED_LOG_RADIUS if raised else LOG_RADIUS
