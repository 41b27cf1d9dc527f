# One image for the plant, every agent and the `tubempc router` stand-in; docker-compose.yml runs them.
#   docker build -t tubempc .                           (installs from the package index)
#   make wheelhouse && docker build --network none -t tubempc .   (offline: the wheels in ./wheelhouse)
# BASE: any Debian-like image with python3 (>= 3.11) and its venv module; `make test-containers` makes one with
# debootstrap (docs/containers.md) because no image can be pulled on its machine.
ARG BASE=python:3.11-slim

FROM ${BASE} AS build
RUN python3 -m venv /opt/tubempc
# the dependencies first (a layer kept while they do not change), from ./wheelhouse when it holds wheels
COPY wheelhouse/ /tmp/wheelhouse/
RUN if ls /tmp/wheelhouse/*.whl >/dev/null 2>&1; then \
        /opt/tubempc/bin/pip install --no-cache-dir --no-index /tmp/wheelhouse/*.whl; \
    fi
COPY pyproject.toml README.md /src/
COPY problem /src/problem
COPY agents /src/agents
COPY plant /src/plant
COPY protocol /src/protocol
COPY tubempc /src/tubempc
# then the project: offline (its build backend, setuptools, is in the wheelhouse too), else from the index
RUN if ls /tmp/wheelhouse/*.whl >/dev/null 2>&1; then \
        /opt/tubempc/bin/pip install --no-cache-dir --no-index --find-links /tmp/wheelhouse /src; \
    else \
        /opt/tubempc/bin/pip install --no-cache-dir /src; \
    fi

FROM ${BASE}
RUN useradd --create-home --uid 1000 --shell /usr/sbin/nologin tubempc
COPY --from=build /opt/tubempc /opt/tubempc
ENV PATH=/opt/tubempc/bin:$PATH PYTHONUNBUFFERED=1
WORKDIR /app
COPY scenarios scenarios
USER tubempc
# the shipped paper scenarios' designs, computed once into the image's cache (~/.cache/tubempc)
RUN tubempc design scenarios/paper.toml > /dev/null && tubempc design scenarios/paper-certified.toml > /dev/null
ENTRYPOINT ["tubempc"]
