# One image for the plant and every agent; docker-compose.yml runs them as separate containers.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY problem problem
COPY agents agents
COPY plant plant
COPY protocol protocol
COPY tubempc tubempc
COPY scenarios scenarios
RUN pip install --no-cache-dir .
ENTRYPOINT ["tubempc"]
