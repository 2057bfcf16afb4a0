# The secure bus profile over docker-compose.yml: TLS on every link, one user per service, and
# the router's access control (README, "Running the bus securely"). Make the set first and hand
# its secret files to the image's user (uid 10001): a bind mount keeps the host's owner and mode.
#   slr certs certs
#   sudo chown 10001 certs/router-key.pem certs/users certs/api-token \
#     certs/passwords/{simulator,perception,control,analysis}
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up
# SLR_CERTS names another folder. Each container gets only the files it needs, read-only: the
# router its certificate, key and user dictionary; every other service the CA and its own
# password, and analysis the API token that every state-changing request then needs. Tools on
# this host connect to tls/localhost:7447 as viewer (certs/viewer.json5).

x-ca: &ca
  type: bind
  source: ${SLR_CERTS:-./certs}/ca.pem
  target: /run/slr/ca.pem
  read_only: true

x-client-env: &client-env
  SLR_ZENOH_CONNECT: tls/router:7447
  SLR_ZENOH_TLS_ROOT_CA: /run/slr/ca.pem
  SLR_ZENOH_PASSWORD_FILE: /run/slr/password

services:
  router:
    environment:
      SLR_ZENOH_LISTEN: tls/0.0.0.0:7447
      SLR_ZENOH_TLS_CERT: /run/slr/router.pem
      SLR_ZENOH_TLS_KEY: /run/slr/router-key.pem
      SLR_ZENOH_USERS_FILE: /run/slr/users
      SLR_ZENOH_ACCESS_CONTROL: "true"
    volumes:
      - type: bind
        source: ${SLR_CERTS:-./certs}/router.pem
        target: /run/slr/router.pem
        read_only: true
      - type: bind
        source: ${SLR_CERTS:-./certs}/router-key.pem
        target: /run/slr/router-key.pem
        read_only: true
      - type: bind
        source: ${SLR_CERTS:-./certs}/users
        target: /run/slr/users
        read_only: true

  perception:
    environment:
      <<: *client-env
      SLR_ZENOH_USER: perception
    volumes:
      - *ca
      - type: bind
        source: ${SLR_CERTS:-./certs}/passwords/perception
        target: /run/slr/password
        read_only: true

  control:
    environment:
      <<: *client-env
      SLR_ZENOH_USER: control
    volumes:
      - *ca
      - type: bind
        source: ${SLR_CERTS:-./certs}/passwords/control
        target: /run/slr/password
        read_only: true

  simulator:
    environment:
      <<: *client-env
      SLR_ZENOH_USER: simulator
    volumes:
      - *ca
      - type: bind
        source: ${SLR_CERTS:-./certs}/passwords/simulator
        target: /run/slr/password
        read_only: true

  analysis:
    environment:
      <<: *client-env
      SLR_ZENOH_USER: analysis
      SLR_API_TOKEN: ""  # the cert set's token below is the API's one token
      SLR_API_TOKEN_FILE: /run/slr/api-token
    volumes:
      - *ca
      - type: bind
        source: ${SLR_CERTS:-./certs}/passwords/analysis
        target: /run/slr/password
        read_only: true
      - type: bind
        source: ${SLR_CERTS:-./certs}/api-token
        target: /run/slr/api-token
        read_only: true
