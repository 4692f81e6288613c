# The generator: scenes, renderer, stream, REST preview. No torch.
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY protocols protocols
COPY generator generator
COPY trainer trainer
COPY orchestration orchestration
RUN pip wheel --no-cache-dir --wheel-dir /wheels ".[generator]"

FROM python:3.11-slim
RUN useradd --create-home --uid 1000 hinted && mkdir /cache && chown hinted /cache
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir --no-index --find-links /wheels "hinted-networks[generator]" && rm -rf /wheels
USER hinted
ENV HINTED_CACHE_DIR=/cache
EXPOSE 5554 8000
CMD ["hinted-generator", "run"]
