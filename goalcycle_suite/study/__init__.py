"""Human studies in the browser: participants play GoalCycle3D in a web page.

    python -m goalcycle_suite.study serve studies/example.toml [--host 127.0.0.1]
        [--port 8000] [--out runs/study]

`studyfile` reads the study file (TOML: consent text, trials with their task or probe,
co-player, dropout and length), `world.TrialWorld` is one participant's trial (the
suite environment, keys -> actions as in the desktop window, the MCAP recording with
source "human"), `server.create_app` is the FastAPI application (the page, the
WebSocket game, the experimenter's page) and `protocol` the messages and their checks.
The page (static/index.html, three.js vendored in static/vendor) draws the world from
the same description as a recording's /world topic.

The web dependencies are the `study` extra: pip install -e '.[study]'. Nothing here
imports the agent package: an agent co-player's `module:function` factory (by default
agent_mpo:load_actor) is imported only when a trial with coplayer = "agent" starts.
"""

from goalcycle_suite.study.studyfile import Study, StudyError, Trial, load_study

__all__ = ["Study", "StudyError", "Trial", "load_study"]
