# The generator: scenes, renderer, stream, REST preview. No torch.
#
# BASE: any Debian-based image with Python >= 3.11 and its venv module. The default is the
# official slim Python image; where no registry is reachable, docker/make-bases.sh builds one
# from Debian's packages (hinted-networks/base:bookworm).
ARG BASE=python:3.11-slim

FROM ${BASE} AS build
# everything is installed into one virtual environment, which the final stage copies whole:
# no wheel, cache or build tree reaches the image's layers
RUN python3 -m venv /opt/hinted
WORKDIR /src
COPY pyproject.toml README.md ./
COPY protocols protocols
COPY generator generator
COPY trainer trainer
COPY orchestration orchestration
RUN /opt/hinted/bin/pip install --no-cache-dir ".[generator]"

FROM ${BASE}
RUN useradd --create-home --uid 1000 hinted && mkdir /cache && chown hinted /cache
COPY --from=build /opt/hinted /opt/hinted
ENV PATH=/opt/hinted/bin:$PATH \
    HINTED_CACHE_DIR=/cache
USER hinted
EXPOSE 5554 8000
CMD ["hinted-generator", "run"]
