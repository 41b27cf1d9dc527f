# One image for the plant, every agent and the `tubempc router` stand-in; docker-compose.yml runs them.
#   docker build -t tubempc .                                      (installs from the package index)
#   make wheelhouse && docker build --network none -t tubempc .   (offline: the wheels in ./wheelhouse)
# BASE: any Debian-like image with python3 (>= 3.11) and its venv module; `make test-containers` makes one with
# debootstrap (docs/containers.md) because no image can be pulled on its machine.
ARG BASE=python:3.11-slim

# the dependencies, from ./wheelhouse when it holds wheels: a stage (and a layer of the image) that is rebuilt only
# when they change, not with every change of the sources
FROM ${BASE} AS deps
RUN python3 -m venv /opt/tubempc
COPY wheelhouse/ /tmp/wheelhouse/
RUN if ls /tmp/wheelhouse/*.whl >/dev/null 2>&1; then \
        /opt/tubempc/bin/pip install --no-cache-dir --no-index /tmp/wheelhouse/*.whl \
        && touch /opt/tubempc/.offline; \
    fi

FROM ${BASE}
RUN useradd --create-home --uid 1000 --shell /usr/sbin/nologin tubempc
COPY --from=deps /opt/tubempc /opt/tubempc
ENV PATH=/opt/tubempc/bin:$PATH PYTHONUNBUFFERED=1
COPY pyproject.toml README.md /src/
COPY problem /src/problem
COPY agents /src/agents
COPY plant /src/plant
COPY protocol /src/protocol
COPY tubempc /src/tubempc
# the project: offline onto the dependencies (its build backend, setuptools, is among them), else from the index
RUN if [ -e /opt/tubempc/.offline ]; then \
        pip install --no-cache-dir --no-index --no-deps --no-build-isolation /src; \
    else \
        pip install --no-cache-dir /src; \
    fi \
    && rm -rf /src
WORKDIR /app
COPY scenarios scenarios
USER tubempc
# the shipped paper scenarios' designs, computed once into the image's cache (~/.cache/tubempc)
RUN tubempc design scenarios/paper.toml > /dev/null && tubempc design scenarios/paper-certified.toml > /dev/null
ENTRYPOINT ["tubempc"]
