# A study on one machine: a Zenoh router, one oracle per environment, N learners, and (profile
# "labelling") the labelling server. docs/deployment.md, "Docker", says how to build the image and
# run this; in short, from the repository root:
#
#   docker build -f docker/Dockerfile -t multi-feedback-rlhf .
#   docker compose -f docker/compose.yaml up -d            # or docker-compose, v1.29 and later
#   LEARNERS=4 docker compose -f docker/compose.yaml up -d  # four learners
#
# Every process of the project joins the router as a Zenoh client (peers behind a router do not hear
# each other with gossip scouting off). How it joins is one file, $ZENOH_CONFIG, the same path in
# every container: the image's /etc/rlhf/zenoh/client.json5 (mode client, connect tcp/router:7447,
# no listener); compose.tls.yaml mounts the mutual-TLS one there instead. The router is rlhf-router
# from this image, which works offline; compose.zenohd.yaml swaps in the official one (eclipse/zenoh).
#
# Nothing is published on the host here: add compose.publish.yaml for the router's port and the
# labelling page (compose.hostnet.yaml, the test's, puts everything on the host's network instead).
#
# Variables (all optional): RLHF_IMAGE (multi-feedback-rlhf:latest); LEARNERS (1), LEARNER_ENV
# (Hopper-v5), LABELLING_ENV (Hopper-v5); ORACLE_OPTIONS, LEARNER_OPTIONS, LABELLING_OPTIONS: appended
# to the command of every service of that kind, e.g. ORACLE_OPTIONS="--beta 1 --mistake-prob 0.1";
# HEALTHCHECK_INTERVAL (30s), how often the answerers' healthcheck asks.

x-rlhf: &rlhf
  image: ${RLHF_IMAGE:-multi-feedback-rlhf:latest}
  init: true  # signals reach the command, and orphaned workers are reaped
  restart: unless-stopped
  environment: &zenoh-env
    ZENOH_CONFIG: /etc/rlhf/zenoh/client.json5

# An answerer is healthy once it answers its status key rlhf/status/<env>/<answerer id>
# (protocol/keys.py), asked through the router like any learner asks. PROBE_CERTIFICATE and
# PROBE_PRIVATE_KEY, where set (compose.tls.yaml), replace the TLS identity of $ZENOH_CONFIG: the
# router's access control lets an answerer's certificate answer queries, not send them.
x-answerer-health: &answerer-health
  test:
    - CMD
    - python
    - -c
    - |
      import json, os, sys, zenoh
      from network.asker import FeedbackClient
      from network.zenoh_config import zenoh_config
      config = zenoh_config(file=os.environ["ZENOH_CONFIG"])
      for key, name in (("connect_certificate", "PROBE_CERTIFICATE"), ("connect_private_key", "PROBE_PRIVATE_KEY")):
          if os.environ.get(name):
              config.insert_json5("transport/link/tls/" + key, json.dumps(os.environ[name]))
      with zenoh.open(config) as session:
          status = FeedbackClient(session, os.environ["RLHF_ENV"]).status(os.environ["RLHF_ANSWERER"], timeout=5.0)
      sys.exit(0 if status is not None else 1)
  interval: ${HEALTHCHECK_INTERVAL:-30s}  # each probe is a Python process of ~1 s of CPU
  timeout: 20s
  retries: 3
  start_period: 15m  # a first start calibrates (later starts read it from the state volume)

services:
  router:
    <<: *rlhf
    command: rlhf-router --listen tcp/0.0.0.0:7447
    environment:
      ZENOH_CONFIG: ""  # not the clients' file: the router would connect to itself

  # One oracle per environment, each with its own answerer id (ids must be unique: add a service,
  # not replicas, for a second oracle of one environment) and its calibration on its own volume.
  oracle-hopper:
    <<: *rlhf
    command: oracle-server --env Hopper-v5 --answerer-id oracle-hopper --state-dir /data/state ${ORACLE_OPTIONS:-}
    environment:
      <<: *zenoh-env
      RLHF_ENV: Hopper-v5
      RLHF_ANSWERER: oracle-hopper
    volumes:
      - oracle-hopper-state:/data/state
    healthcheck: *answerer-health
    depends_on:
      - router

  oracle-halfcheetah:
    <<: *rlhf
    command: oracle-server --env HalfCheetah-v5 --answerer-id oracle-halfcheetah --state-dir /data/state ${ORACLE_OPTIONS:-}
    environment:
      <<: *zenoh-env
      RLHF_ENV: HalfCheetah-v5
      RLHF_ANSWERER: oracle-halfcheetah
    volumes:
      - oracle-halfcheetah-state:/data/state
    healthcheck: *answerer-health
    depends_on:
      - router

  # N learners of LEARNER_ENV. Each replica keeps its run in /data/runs/<its hostname> (a restarted
  # container resumes there; a recreated one starts a new run) and takes its seed from that name,
  # so replicas do not repeat each other; a --seed in LEARNER_OPTIONS wins. A learner that finishes
  # its --timesteps exits 0 and stays stopped; one that fails is restarted and resumes. Learners
  # start once oracle-hopper answers: with another LEARNER_ENV, name that environment's oracle below.
  learner:
    <<: *rlhf
    restart: on-failure
    entrypoint:
      - sh
      - -c
      - >-
        name=$$(hostname);
        exec learner-client --run-dir "/data/runs/$$name"
        --seed "$$(( $$(echo "$$name" | cksum | cut -d' ' -f1) % 100000 ))" --no-progress "$$@"
      - learner-client
    command: --env ${LEARNER_ENV:-Hopper-v5} ${LEARNER_OPTIONS:-}
    volumes:
      - learner-runs:/data/runs
    deploy:
      replicas: ${LEARNERS:-1}
    stop_grace_period: 1m  # SIGTERM: a checkpoint and the summary, then exit 0
    depends_on:
      oracle-hopper:
        condition: service_healthy

  # People answer in a web page (port 8300, published by compose.publish.yaml). It starts only with
  # --profile labelling, once its labellers file exists:
  #   docker compose -f docker/compose.yaml --profile labelling run --rm labelling \
  #     labelling-server labellers add alice --file /data/labelling/labellers.toml --url http://HOST:8300/
  labelling:
    <<: *rlhf
    profiles: [labelling]
    command: >-
      labelling-server --env ${LABELLING_ENV:-Hopper-v5} --answerer-id labelling --state-dir /data/labelling
      --host 0.0.0.0 --port 8300 --labellers /data/labelling/labellers.toml ${LABELLING_OPTIONS:-}
    environment:
      <<: *zenoh-env
      RLHF_ENV: ${LABELLING_ENV:-Hopper-v5}
      RLHF_ANSWERER: labelling
    volumes:
      - labelling-state:/data/labelling
    healthcheck: *answerer-health
    depends_on:
      - router

volumes:
  oracle-hopper-state:
  oracle-halfcheetah-state:
  learner-runs:
  labelling-state:
