# The secured variant of docker-compose.yml: every link TLS with mutual authentication, and the router's
# access-control list (router.json5) lets the plant alone publish control and states and agent i alone
# publish its own plans, commands, ready and announcement and declare its own liveliness tokens.
#   .venv/bin/tubempc secure scenarios/paper.toml --out secure --host router
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up --build
# Each container mounts only its own config (it embeds that process's private key); ./secure/ca.key is needed
# by none of them.
services:
  router:
    command: ["--config", "/secure/router.json5", "--listen", "tls/0.0.0.0:7447"]
    volumes: ["./secure/router.json5:/secure/router.json5:ro"]
  plant:
    command: ["plant", "--scenario", "scenarios/paper.toml", "--run", "compose", "--out", "/out", "--rerun", "save",
              "--mode", "client", "--connect", "tls/router:7447", "--secure", "/secure"]
    volumes: ["./secure/plant.json5:/secure/plant.json5:ro"]
  agent1:
    command: ["agent", "--scenario", "scenarios/paper.toml", "--id", "1", "--run", "compose",
              "--mode", "client", "--connect", "tls/router:7447", "--secure", "/secure"]
    volumes: ["./secure/agent-1.json5:/secure/agent-1.json5:ro"]
  agent2:
    command: ["agent", "--scenario", "scenarios/paper.toml", "--id", "2", "--run", "compose",
              "--mode", "client", "--connect", "tls/router:7447", "--secure", "/secure"]
    volumes: ["./secure/agent-2.json5:/secure/agent-2.json5:ro"]
  agent3:
    command: ["agent", "--scenario", "scenarios/paper.toml", "--id", "3", "--run", "compose",
              "--mode", "client", "--connect", "tls/router:7447", "--secure", "/secure"]
    volumes: ["./secure/agent-3.json5:/secure/agent-3.json5:ro"]
