"""The documentation's pictures: `MUJOCO_GL=osmesa python docs/make_images.py`.

docs/images/world.png: a complex five-goal world (seed 3) 12 s into an episode in which
the expert bot plays the focal avatar beside the bot co-player, from the focal player's
third-person camera and from above.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "images", "world.png")


def main() -> int:
    import imageio.v3 as iio

    from goalcycle_suite import suite
    from goalcycle_suite.bots.baselines import PrivilegedActor
    from goalcycle_suite.bots.expert import ExpertBot
    from goalcycle_suite.viewing.video import FrameRenderer, focal_pitch

    env = suite.load("goalcycle", "complex_five_goals", task_kwargs={"random": 3})
    actor = PrivilegedActor(env, ExpertBot())
    timestep = env.reset()
    actor.observe_first(timestep)
    for _ in range(360):  # 12 s at 30 steps/s
        action = actor.select_action(timestep.observation)
        timestep = env.step(action)
        actor.observe(action, timestep)
    with FrameRenderer(env.physics, "follow+top_down", size=(360, 480)) as renderer:
        image = renderer.render(focal_pitch(env))
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    iio.imwrite(OUT, image)
    print(OUT, image.shape)
    return 0


if __name__ == "__main__":
    sys.exit(main())
