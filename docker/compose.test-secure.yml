# `make test-containers`, secured: after docker-compose.yml, docker-compose.secure.yml and compose.test.yml, the
# configs of `tubempc secure scenarios/paper.toml --host router --out TUBEMPC_SECURE` on tls/ endpoints.
services:
  router:
    command: ["router", "--secure", "/secure", "--listen", "tls/127.0.0.1:${TUBEMPC_PORT}"]
    volumes: ["${TUBEMPC_SECURE}/router.json5:/secure/router.json5:ro"]
  plant:
    command: ["plant", "--scenario", "scenarios/paper.toml", "--run", "compose", "--out", "/out", "--rerun", "save",
              "--mode", "client", "--connect", "tls/router:${TUBEMPC_PORT}", "--secure", "/secure"]
    volumes: ["${TUBEMPC_SECURE}/plant.json5:/secure/plant.json5:ro"]
  agent1:
    command: ["agent", "--scenario", "scenarios/paper.toml", "--id", "1", "--run", "compose",
              "--mode", "client", "--connect", "tls/router:${TUBEMPC_PORT}", "--secure", "/secure"]
    volumes: ["${TUBEMPC_SECURE}/agent-1.json5:/secure/agent-1.json5:ro"]
  agent2:
    command: ["agent", "--scenario", "scenarios/paper.toml", "--id", "2", "--run", "compose",
              "--mode", "client", "--connect", "tls/router:${TUBEMPC_PORT}", "--secure", "/secure"]
    volumes: ["${TUBEMPC_SECURE}/agent-2.json5:/secure/agent-2.json5:ro"]
  agent3:
    command: ["agent", "--scenario", "scenarios/paper.toml", "--id", "3", "--run", "compose",
              "--mode", "client", "--connect", "tls/router:${TUBEMPC_PORT}", "--secure", "/secure"]
    volumes: ["${TUBEMPC_SECURE}/agent-3.json5:/secure/agent-3.json5:ro"]
