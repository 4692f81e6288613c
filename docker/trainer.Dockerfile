# The trainer, on the official PyTorch CUDA runtime image (torch and torchvision come with it).
FROM pytorch/pytorch:2.5.1-cuda12.4-cudnn9-runtime AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY protocols protocols
COPY generator generator
COPY trainer trainer
COPY orchestration orchestration
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels . \
 && pip wheel --no-cache-dir --wheel-dir /wheels pyzmq "pydantic>=2.6" "pydantic-settings>=2.7" \
    "pyyaml>=6" "matplotlib>=3.8" "tqdm>=4.66"

FROM pytorch/pytorch:2.5.1-cuda12.4-cudnn9-runtime
RUN useradd --create-home --uid 1000 hinted && mkdir /runs && chown hinted /runs
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir --no-index --find-links /wheels hinted-networks pyzmq pydantic \
    pydantic-settings pyyaml matplotlib tqdm \
 && rm -rf /wheels
USER hinted
EXPOSE 5555
CMD ["hinted-train", "--help"]
