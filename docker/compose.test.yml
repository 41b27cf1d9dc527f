# `make test-containers` (docker/test-containers.sh): the shipped docker-compose.yml as it runs on a machine that
# can pull no image and must keep its network as it is: `tubempc router` (the project's image) in place of zenohd,
# host networking (the engine runs with --iptables=false --bridge=none) with `router` mapped to 127.0.0.1, a free
# port TUBEMPC_PORT, and the output in TUBEMPC_OUT.
services:
  router:
    image: tubempc
    command: ["router", "--listen", "tcp/127.0.0.1:${TUBEMPC_PORT}"]
    network_mode: host
  plant:
    network_mode: host
    extra_hosts: ["router:127.0.0.1"]
    command: ["plant", "--scenario", "scenarios/paper.toml", "--run", "compose", "--out", "/out", "--rerun", "save",
              "--mode", "client", "--connect", "tcp/router:${TUBEMPC_PORT}"]
    volumes: ["${TUBEMPC_OUT}:/out"]
  agent1:
    network_mode: host
    extra_hosts: ["router:127.0.0.1"]
    command: ["agent", "--scenario", "scenarios/paper.toml", "--id", "1", "--run", "compose",
              "--mode", "client", "--connect", "tcp/router:${TUBEMPC_PORT}"]
  agent2:
    network_mode: host
    extra_hosts: ["router:127.0.0.1"]
    command: ["agent", "--scenario", "scenarios/paper.toml", "--id", "2", "--run", "compose",
              "--mode", "client", "--connect", "tcp/router:${TUBEMPC_PORT}"]
  agent3:
    network_mode: host
    extra_hosts: ["router:127.0.0.1"]
    command: ["agent", "--scenario", "scenarios/paper.toml", "--id", "3", "--run", "compose",
              "--mode", "client", "--connect", "tcp/router:${TUBEMPC_PORT}"]
