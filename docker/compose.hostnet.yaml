# Every container on the host's network and every link on 127.0.0.1, for the docker test
# (tests/docker/) and for debugging on one machine; no container network is made. On top of
# compose.yaml (and compose.tls.yaml):
#
#   HOSTNET_ROUTER_LISTEN=tcp/127.0.0.1:17447 HOSTNET_ZENOH_CONFIG=$PWD/client.json5 \
#     docker compose -f docker/compose.yaml -f docker/compose.hostnet.yaml up -d
#
# HOSTNET_ROUTER_LISTEN: where the router listens (default tcp/127.0.0.1:7447; tls/... with
# compose.tls.yaml, whose router file it overrides only there). HOSTNET_ZENOH_CONFIG: the Zenoh
# configuration of every other container (it replaces compose.tls.yaml's client file too),
# connecting there and listening nowhere, e.g.
#   { mode: "client", connect: { endpoints: ["tcp/127.0.0.1:17447"] }, listen: { endpoints: [] } }
# The labelling page listens on all the host's interfaces: add --host 127.0.0.1 to LABELLING_OPTIONS.
# Not with compose.publish.yaml: a container on the host's network publishes nothing.

x-client: &client
  network_mode: host
  volumes:
    - ${HOSTNET_ZENOH_CONFIG:?set HOSTNET_ZENOH_CONFIG to a Zenoh client configuration (see compose.hostnet.yaml)}:/etc/rlhf/zenoh/client.json5:ro

services:
  router:
    network_mode: host
    command: rlhf-router --listen ${HOSTNET_ROUTER_LISTEN:-tcp/127.0.0.1:7447}
  oracle-hopper: *client
  oracle-halfcheetah: *client
  learner: *client
  labelling: *client
