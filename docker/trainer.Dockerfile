# The trainer.
#
# BASE: by default the official PyTorch CUDA runtime image, whose torch and torchvision the
# trainer uses. Any Debian-based image with Python >= 3.11 and venv works with TORCH=cpu
# (docker/make-bases.sh builds one from Debian's packages where no registry is reachable).
#
# TORCH, where torch and torchvision come from:
#   base (default)  the base image's own (the official PyTorch image has them)
#   cpu             the CPU-only build, for hosts without a GPU (about 200 MB instead of GBs):
#                   the torch and torchvision wheel files in docker/wheels/ where it holds a
#                   torch wheel (their dependencies from the index), otherwise from TORCH_INDEX
#   "REQUIREMENTS"  these pip requirements, e.g. "torch==2.5.1 torchvision==0.20.1", with
#                   docker/wheels/ searched first
# docker/wheels/ is part of the build context (see its README): a host with a local wheel
# directory puts torch there once instead of downloading it on every build.
ARG BASE=pytorch/pytorch:2.5.1-cuda12.4-cudnn9-runtime

FROM ${BASE} AS build
ARG TORCH=base
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
# the trainer's extras; tensorboard serves --tensorboard
ARG EXTRAS=trainer,tensorboard
# one virtual environment that the final stage copies whole (no wheel reaches the image's
# layers); it sees the base image's site-packages, where the official image keeps torch
RUN python3 -m venv --system-site-packages /opt/hinted
COPY docker/wheels /wheels
RUN set -eu; pip=/opt/hinted/bin/pip; \
    case "$TORCH" in \
      base) /opt/hinted/bin/python -c "import torch, torchvision" 2>/dev/null || { \
              echo "TORCH=base, but the base image has no torch and torchvision:" \
                   "build with --build-arg TORCH=cpu (or TORCH='torch==... torchvision==...')" >&2; \
              exit 1; } ;; \
      cpu) if ls /wheels/torch-*.whl >/dev/null 2>&1; then \
              $pip install --no-cache-dir $(ls /wheels/torch-*.whl /wheels/torchvision-*.whl 2>/dev/null); \
           else \
              $pip install --no-cache-dir --index-url "$TORCH_INDEX" torch torchvision; \
           fi ;; \
      *) $pip install --no-cache-dir --find-links /wheels $TORCH ;; \
    esac
WORKDIR /src
COPY pyproject.toml README.md ./
COPY protocols protocols
COPY generator generator
COPY trainer trainer
COPY orchestration orchestration
# torch stays the one installed above (a constraint), and a torchvision that does not load with
# it (a CUDA build beside a CPU-only torch: no CPU build at hand) is removed again, with a note:
# the small CNN trains without it, the torchvision backbones say what is missing
RUN set -eu; py=/opt/hinted/bin/python; \
    $py -c "import importlib.metadata as m; print('torch==' + m.version('torch'))" > /tmp/pins.txt; \
    /opt/hinted/bin/pip install --no-cache-dir --find-links /wheels --constraint /tmp/pins.txt \
        ".[$EXTRAS]"; \
    if ! $py -c "import torchvision" 2>/dev/null; then \
        /opt/hinted/bin/pip uninstall -y -q torchvision; \
        echo "NOTE: no torchvision build loads with this torch; --backbone small only" \
             "(googlenet and the resnets need one: see docker/wheels/README.md)"; \
    fi; \
    $py -c "import torch, zmq, yaml, matplotlib; print('torch', torch.__version__)"

FROM ${BASE}
RUN useradd --create-home --uid 1000 hinted && mkdir /runs && chown hinted /runs
COPY --from=build /opt/hinted /opt/hinted
ENV PATH=/opt/hinted/bin:$PATH \
    MPLBACKEND=Agg
USER hinted
EXPOSE 5555
CMD ["hinted-train", "--help"]
