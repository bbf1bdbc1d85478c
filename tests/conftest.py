import os

# Offscreen rendering without a GPU goes through Mesa (Debian's libosmesa6).
os.environ.setdefault("MUJOCO_GL", "osmesa")
