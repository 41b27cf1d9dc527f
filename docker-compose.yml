# The paper scenario as the deployment used beyond one host: a Zenoh router (zenohd, the eclipse/zenoh image) and
# the plant and every agent in their own container, each a Zenoh *client* of the router.
#   docker compose up --build     -> results in ./out/compose (trajectory.csv, summary.json, run.rrd)
# Secured (TLS + mTLS, the router's access-control list decides who may publish what):
#   .venv/bin/tubempc secure scenarios/paper.toml --out secure --host router
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up --build
# To watch live, run a Rerun viewer on the host (`rerun`) and change the plant's --rerun to
# connect=rerun+http://host.docker.internal:9876/proxy. ZENOH_VERSION picks the router image (default: the version
# the tubempc image installs, 1.10.2 today).
x-tubempc: &tubempc
  build: .
  image: tubempc
  depends_on: [router]
  restart: "no"

services:
  router:
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    command: ["--no-multicast-scouting", "--listen", "tcp/0.0.0.0:7447"]
    restart: "no"
  plant:
    <<: *tubempc
    command: ["plant", "--scenario", "scenarios/paper.toml", "--run", "compose", "--out", "/out", "--rerun", "save",
              "--mode", "client", "--connect", "tcp/router:7447"]
    volumes: ["./out/compose:/out"]
    extra_hosts: ["host.docker.internal:host-gateway"]
  agent1:
    <<: *tubempc
    command: ["agent", "--scenario", "scenarios/paper.toml", "--id", "1", "--run", "compose",
              "--mode", "client", "--connect", "tcp/router:7447"]
  agent2:
    <<: *tubempc
    command: ["agent", "--scenario", "scenarios/paper.toml", "--id", "2", "--run", "compose",
              "--mode", "client", "--connect", "tcp/router:7447"]
  agent3:
    <<: *tubempc
    command: ["agent", "--scenario", "scenarios/paper.toml", "--id", "3", "--run", "compose",
              "--mode", "client", "--connect", "tcp/router:7447"]
