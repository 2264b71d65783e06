# Mutual TLS and access control, on top of compose.yaml: the router is docker/zenoh/router-mtls-acl.json5,
# every other process a client of it with docker/zenoh/client-mtls.json5 (mounted on the clients'
# $ZENOH_CONFIG, /etc/rlhf/zenoh/client.json5). docs/deployment.md says how to make the certificates.
#
#   CERTS=/srv/study/certs docker compose -f docker/compose.yaml -f docker/compose.tls.yaml up -d
#
# CERTS (required; keep it out of version control) holds ca.pem, the study's certificate authority, and
# a certificate (NAME.pem) and its key (NAME.key, readable by uid 1000, the image's user) for each of:
#   router     subjectAltName DNS:router, and every name other machines reach it by;
#   oracle     CN oracle      (an answerer: the access control lets it answer, not ask);
#   labelling  CN labelling   (an answerer);
#   learner    CN learner     (an asker);
#   asker      CN asker       (an asker: the answerers' healthcheck asks with it).
# Each container sees its own pair as /certs/client.pem and /certs/client.key, as client-mtls.json5
# expects. To let learners on other machines in, publish the router with compose.publish.yaml
# (ROUTER_PUBLISH=0.0.0.0:7447); they connect to tls/<this machine>:7447 with a learner certificate.

x-ca: &ca ${CERTS:?set CERTS to the directory of ca.pem and the certificates (see compose.tls.yaml)}/ca.pem:/certs/ca.pem:ro
x-client-config: &client-config ./zenoh/client-mtls.json5:/etc/rlhf/zenoh/client.json5:ro
x-probe-certificate: &probe-certificate ${CERTS}/asker.pem:/certs/probe.pem:ro
x-probe-key: &probe-key ${CERTS}/asker.key:/certs/probe.key:ro
x-probe-env: &probe-env
  PROBE_CERTIFICATE: /certs/probe.pem
  PROBE_PRIVATE_KEY: /certs/probe.key

services:
  router:
    command: rlhf-router  # listens where its file says: tls/0.0.0.0:7447
    environment:
      ZENOH_CONFIG: /etc/rlhf/zenoh/router.json5
    volumes:
      - ./zenoh/router-mtls-acl.json5:/etc/rlhf/zenoh/router.json5:ro
      - *ca
      - ${CERTS}/router.pem:/certs/router.pem:ro
      - ${CERTS}/router.key:/certs/router.key:ro

  oracle-hopper:
    environment: *probe-env
    volumes: &oracle-certs
      - *client-config
      - *ca
      - ${CERTS}/oracle.pem:/certs/client.pem:ro
      - ${CERTS}/oracle.key:/certs/client.key:ro
      - *probe-certificate
      - *probe-key

  oracle-halfcheetah:
    environment: *probe-env
    volumes: *oracle-certs

  learner:
    volumes:
      - *client-config
      - *ca
      - ${CERTS}/learner.pem:/certs/client.pem:ro
      - ${CERTS}/learner.key:/certs/client.key:ro

  labelling:
    environment: *probe-env
    volumes:
      - *client-config
      - *ca
      - ${CERTS}/labelling.pem:/certs/client.pem:ro
      - ${CERTS}/labelling.key:/certs/client.key:ro
      - *probe-certificate
      - *probe-key
