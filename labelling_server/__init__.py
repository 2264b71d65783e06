"""``labelling-server``: people answer the feedback protocol's queries in a web page.

It joins the Zenoh network as an answerer of the same query keys as ``oracle-server`` (for all or
some feedback types), so a learner cannot tell which of the two answered.
"""

import os

# MuJoCo picks its OpenGL backend when it is first imported: EGL renders offscreen, without a
# display or a GPU. Set before anything imports mujoco (worker processes inherit it).
os.environ.setdefault("MUJOCO_GL", "egl")
