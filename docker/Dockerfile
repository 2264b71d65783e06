# One image with every command of the project: oracle-server, oracle-ask, learner-client,
# labelling-server, rlhf-router, ... (pyproject.toml's console scripts). How to build and run it:
# docs/deployment.md, "Docker". Build from the repository root:
#
#   docker build -f docker/Dockerfile -t multi-feedback-rlhf .
#
# Build arguments:
#   BASE_IMAGE       any Debian-like image with Python 3.11 or later and its venv module (default: the
#                    official slim one); with WHEELHOUSE_URL, the Python the wheels were made for.
#   APT_PACKAGES     system libraries of offscreen rendering (EGL: the labelling server's clips);
#                    empty: none (the base image has them, or no labelling server runs).
#   WHEELHOUSE_URL   without a registry: where pip finds every dependency as a wheel, e.g. a directory
#                    made by `pip wheel` and served with `python3 -m http.server` on the building machine
#                    (build with --network host); pip then uses no index at all.
#   PIP_INDEX_URL    a mirror of PyPI (default: PyPI); TORCH_INDEX_URL: where torch's CPU build comes from.

ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ARG APT_PACKAGES="libegl1 libopengl0 libegl-mesa0 libgl1-mesa-dri"
RUN set -eu; \
    if [ -n "$APT_PACKAGES" ]; then \
        apt-get update; \
        DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends $APT_PACKAGES; \
        rm -rf /var/lib/apt/lists/*; \
    fi; \
    useradd --create-home --uid 1000 --user-group rlhf; \
    mkdir -p /data/state /data/runs /data/labelling /etc/rlhf/zenoh; \
    chown -R rlhf:rlhf /data

# The Zenoh side of docker/compose.yaml: a client of the router "router" that listens nowhere (a
# client needs no listener, and one on 7447 would take the router's port on a host network).
RUN printf '%s\n' \
    '// A process of the project as a Zenoh client of the router of docker/compose.yaml.' \
    '{' \
    '  mode: "client",' \
    '  connect: { endpoints: ["tcp/router:7447"] },' \
    '  listen: { endpoints: [] },' \
    '}' > /etc/rlhf/zenoh/client.json5

ARG WHEELHOUSE_URL=""
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG PIP_INDEX_URL
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PIP_ROOT_USER_ACTION=ignore

# Dependencies first, read from pyproject.toml alone: a change of the code reuses this layer.
COPY pyproject.toml /tmp/pyproject.toml
RUN set -eu; \
    python3 -m venv /opt/venv; \
    python3 -c 'import tomllib; print("\n".join(tomllib.load(open("/tmp/pyproject.toml", "rb"))["project"]["dependencies"]))' \
        > /tmp/requirements.txt; \
    if [ -n "$WHEELHOUSE_URL" ]; then \
        /opt/venv/bin/pip install --no-index --find-links "$WHEELHOUSE_URL" -r /tmp/requirements.txt; \
    else \
        /opt/venv/bin/pip install --index-url "$TORCH_INDEX_URL" "$(grep '^torch[=<>!~ ]' /tmp/requirements.txt)"; \
        /opt/venv/bin/pip install -r /tmp/requirements.txt; \
    fi; \
    rm /tmp/requirements.txt /tmp/pyproject.toml

COPY . /tmp/src
RUN set -eu; \
    if [ -n "$WHEELHOUSE_URL" ]; then \
        /opt/venv/bin/pip install --no-deps --no-index --find-links "$WHEELHOUSE_URL" /tmp/src; \
    else \
        /opt/venv/bin/pip install --no-deps /tmp/src; \
    fi; \
    /opt/venv/bin/pip check; \
    rm -rf /tmp/src

# MUJOCO_GL stays unset: the labelling server chooses egl itself, and the rest never renders (with
# MUJOCO_GL=egl, importing mujoco fails where the EGL libraries are missing).
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MPLCONFIGDIR=/tmp/matplotlib
USER rlhf
WORKDIR /data
# The router's port; the labelling server's page.
EXPOSE 7447 8300
CMD ["oracle-server", "--help"]
