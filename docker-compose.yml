# The paper scenario with the plant and each agent in its own container (one host per process).
#   docker compose up --build     -> results in ./out/compose (trajectory.csv, summary.json, run.rrd)
# The agents find the plant through its service name; Zenoh gossip then links the agents
# to each other directly, so plans go agent to agent. To watch live, run a Rerun viewer on
# the host (`rerun`) and change the plant's --rerun to connect=rerun+http://host.docker.internal:9876/proxy.
x-agent: &agent
  build: .
  image: tubempc
  depends_on: [plant]
  restart: "no"

services:
  plant:
    build: .
    image: tubempc
    command: ["plant", "--scenario", "scenarios/paper.toml", "--run", "compose", "--out", "/out",
              "--listen", "tcp/0.0.0.0:7447", "--rerun", "save"]
    volumes: ["./out/compose:/out"]
    extra_hosts: ["host.docker.internal:host-gateway"]
  agent1:
    <<: *agent
    command: ["agent", "--scenario", "scenarios/paper.toml", "--id", "1", "--run", "compose",
              "--listen", "tcp/0.0.0.0:7448", "--connect", "tcp/plant:7447"]
  agent2:
    <<: *agent
    command: ["agent", "--scenario", "scenarios/paper.toml", "--id", "2", "--run", "compose",
              "--listen", "tcp/0.0.0.0:7448", "--connect", "tcp/plant:7447"]
  agent3:
    <<: *agent
    command: ["agent", "--scenario", "scenarios/paper.toml", "--id", "3", "--run", "compose",
              "--listen", "tcp/0.0.0.0:7448", "--connect", "tcp/plant:7447"]
