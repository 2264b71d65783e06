# What the host publishes, on top of compose.yaml (and compose.tls.yaml): the router, for learners
# and tools outside this compose project, and the labelling page.
#
#   docker compose -f docker/compose.yaml -f docker/compose.publish.yaml up -d
#
# ROUTER_PUBLISH (127.0.0.1:7447) and LABELLING_PUBLISH (127.0.0.1:8300): [address:]port on the host.
# Loopback by default; a router published beyond this machine (0.0.0.0:7447) should be the TLS one.

services:
  router:
    ports:
      - ${ROUTER_PUBLISH:-127.0.0.1:7447}:7447
  labelling:
    ports:
      - ${LABELLING_PUBLISH:-127.0.0.1:8300}:8300
