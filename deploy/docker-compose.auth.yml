# Override: the router with zenoh-router-auth.json5 (user/password login and an access-control
# list), every service logging in. See deploy/README.md, "Authentication and access control".
#
#   cp deploy/credentials.txt.example deploy/credentials.txt    # change every password; chmod 600
#   export SPF_LEARNER_PASSWORD=... SPF_RECORDER_PASSWORD=... SPF_ACTOR_PASSWORD=...  # the same ones
#   docker compose -f docker-compose.yml -f deploy/docker-compose.auth.yml up -d --scale actor=4
#
# The router reads the credentials file mounted at /deploy/credentials.txt (SPF_CREDENTIALS_FILE
# picks another host file); the services log in with SPF_BUS__USER / SPF_BUS__PASSWORD, their
# passwords taken from the variables above (compose refuses to start if one is unset).
services:
  router:
    command: ["-c", "/deploy/zenoh-router-auth.json5"]
    working_dir: /     # the config's dictionary_file "deploy/credentials.txt" is relative to it
    volumes:
      - ./deploy/zenoh-router-auth.json5:/deploy/zenoh-router-auth.json5:ro
      - "${SPF_CREDENTIALS_FILE:-./deploy/credentials.txt}:/deploy/credentials.txt:ro"
  learner:
    environment:
      SPF_BUS__USER: learner
      SPF_BUS__PASSWORD: "${SPF_LEARNER_PASSWORD:?set SPF_LEARNER_PASSWORD to the learner's password}"
  recorder:
    environment:
      SPF_BUS__USER: recorder
      SPF_BUS__PASSWORD: "${SPF_RECORDER_PASSWORD:?set SPF_RECORDER_PASSWORD to the recorder's password}"
  actor:
    environment:
      SPF_BUS__USER: actor
      SPF_BUS__PASSWORD: "${SPF_ACTOR_PASSWORD:?set SPF_ACTOR_PASSWORD to the actors' password}"
