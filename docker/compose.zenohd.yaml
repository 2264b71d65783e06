# The official Zenoh router, zenohd (image eclipse/zenoh), instead of rlhf-router, where a registry
# can be reached; on top of compose.yaml (and compose.tls.yaml, then this file last):
#
#   docker compose -f docker/compose.yaml -f docker/compose.zenohd.yaml up -d
#   ZENOHD_ARGS="-c /etc/rlhf/zenoh/router.json5" CERTS=... docker compose -f docker/compose.yaml \
#     -f docker/compose.tls.yaml -f docker/compose.zenohd.yaml up -d
#
# ZENOH_VERSION: the image's tag (1.10.2, the version of the eclipse-zenoh package the project pins).
# ZENOHD_ARGS: zenohd's options (default: tcp on 7447, no multicast scouting); with compose.tls.yaml,
# -c /etc/rlhf/zenoh/router.json5 reads the same mutual-TLS and access-control file rlhf-router reads.

services:
  router:
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    command: ${ZENOHD_ARGS:---listen tcp/0.0.0.0:7447 --no-multicast-scouting}
