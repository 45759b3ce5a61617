# A `zenoh` block for a gateway that only named operators may command. Merge it into the gateway's
# config (its `listen`/`connect` stay yours). The three sections are Zenoh's own config, passed to
# Zenoh as they are (https://zenoh.io/docs/manual/access-control/ for the schema):
#   access_control -> Zenoh's ACL: default deny; everyone may read the gateway's streams, query its
#                     status and send it truth; only the subject `operators` may put on .../cmd/**
#   auth           -> transport/auth: user/password (a peer that cannot authenticate is not let in;
#                     `dictionary_file` lists `user:password` lines of the peers this side accepts)
#   tls            -> transport/link/tls, for `tls/<host>:<port>` endpoints: a CA, this side's
#                     certificate and key, enable_mtls: true to require client certificates too
#                     (then subjects can name `cert_common_names`)
# Paths are read by Zenoh relative to the working directory: give absolute ones.
zenoh:
  enabled: true
  prefix: elastic-hil
  mode: peer
  listen: ["tcp/127.0.0.1:7448"]    # or ["tls/127.0.0.1:7448"] with the tls section below
  connect: []
  auth:
    usrpwd:
      user: gateway
      password: change-me
      dictionary_file: /etc/elastic-hil/zenoh-users.txt   # lines `operator:secret`, `viewer:secret2`, ...
  # tls:
  #   root_ca_certificate: /etc/elastic-hil/ca.pem
  #   listen_certificate: /etc/elastic-hil/gateway.pem
  #   listen_private_key: /etc/elastic-hil/gateway.key
  #   enable_mtls: true
  access_control:
    enabled: true
    default_permission: deny
    rules:
      - id: command
        permission: allow
        flows: [ingress]
        messages: [put]
        key_exprs: ["elastic-hil/*/gateway/cmd/**"]
      - id: hear-commands       # our subscriber's declaration: clients route their requests to us
        permission: allow
        flows: [egress]
        messages: [declare_subscriber]
        key_exprs: ["elastic-hil/*/gateway/cmd/**"]
      - id: streams
        permission: allow
        flows: [egress, ingress]
        messages: [put, declare_subscriber]
        key_exprs: ["elastic-hil/*/gateway/measurement", "elastic-hil/*/gateway/estimate",
                    "elastic-hil/*/gateway/command", "elastic-hil/*/gateway/diagnostics",
                    "elastic-hil/*/gateway/events", "elastic-hil/*/truth"]
      - id: status
        permission: allow
        flows: [egress, ingress]
        messages: [declare_queryable, query, reply]
        key_exprs: ["elastic-hil/*/gateway/status"]
    subjects:
      - id: operators
        usernames: [operator]
      - id: everyone            # no field: every peer
    policies:
      - rules: [command]
        subjects: [operators]
      - rules: [hear-commands, streams, status]
        subjects: [everyone]
