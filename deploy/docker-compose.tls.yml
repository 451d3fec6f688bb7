# Override: every link over TLS, with mutual TLS (the router refuses a client whose certificate the
# project's CA did not sign): the router with deploy/zenoh-router-tls.json5, every service dialling
# tls/router:7447 with its own certificate.
#
#   spf credentials --tls --host router --host <name actors on other hosts dial> --out deploy
#   docker compose -f docker-compose.yml -f deploy/docker-compose.tls.yml up -d --build --scale actor=4
#
# `spf credentials --tls` writes deploy/tls/ (ca.pem, the router's certificate for the names given
# with --host, one certificate per identity) and deploy/zenoh-router-tls.json5; keep ca-key.pem off the
# machines. The replicas of the scaled `actor` service share the actor-0 certificate: mutual TLS proves
# they hold a certificate of this CA, not which actor they are (for one identity per actor, combine
# with deploy/docker-compose.auth.yml's logins and ACL). tests/test_compose_topology.py runs this
# topology as local processes.
x-tls-client: &tls-client
  SPF_BUS__CONNECT: '["tls/router:7447"]'
  SPF_BUS__TLS_ROOT_CA: "/deploy/tls/ca.pem"
  SPF_BUS__TLS_MTLS: "true"

services:
  router:
    command: ["-c", "/deploy/zenoh-router-tls.json5"]
    working_dir: /     # the config's deploy/tls/... paths are relative to it
    volumes:
      - ./deploy/zenoh-router-tls.json5:/deploy/zenoh-router-tls.json5:ro
      - ./deploy/tls:/deploy/tls:ro

  learner:
    volumes:
      - ./deploy/tls:/deploy/tls:ro
    environment:
      <<: *tls-client
      SPF_BUS__TLS_CERTIFICATE: "/deploy/tls/learner.pem"
      SPF_BUS__TLS_PRIVATE_KEY: "/deploy/tls/learner-key.pem"

  recorder:
    volumes:
      - ./deploy/tls:/deploy/tls:ro
    environment:
      <<: *tls-client
      SPF_BUS__TLS_CERTIFICATE: "/deploy/tls/recorder.pem"
      SPF_BUS__TLS_PRIVATE_KEY: "/deploy/tls/recorder-key.pem"

  actor:
    volumes:
      - ./deploy/tls:/deploy/tls:ro
    environment:
      <<: *tls-client
      SPF_BUS__TLS_CERTIFICATE: "/deploy/tls/actor-0.pem"
      SPF_BUS__TLS_PRIVATE_KEY: "/deploy/tls/actor-0-key.pem"
