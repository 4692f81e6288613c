# The online training farm: generator replicas feeding one trainer, and the REST preview.
#
#   docker compose up                              # CPU host: 2 generators, trainer on the CPU
#   docker compose up --scale generator=4          # more replicas (each draws its own stream)
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up   # trainer on a GPU
#   docker compose -f docker-compose.yml -f docker-compose.curve.yml up # CURVE (hinted-farm keys)
#
# With nothing in ./tiles it trains on the built-in synthetic region. Every setting is an
# environment variable below: set it in the shell or in a .env file beside this one; an empty
# value means the default (see `hinted-generator run --help` and `hinted-train --help`):
# HINTED_* for the generators and the preview, HINTED_TRAINER_* for the trainer.
#
# Building: the bases are the official Python and PyTorch images unless HINTED_GENERATOR_BASE /
# HINTED_TRAINER_BASE name others (docker/make-bases.sh builds one where no registry is
# reachable); HINTED_TRAINER_TORCH=cpu builds a CPU-only trainer for hosts without a GPU (see
# docker/trainer.Dockerfile). CI builds and runs this file on a real engine: tests/engine/.
name: hinted-networks

x-generator-env: &generator-env
  HINTED_TILES: /tiles
  HINTED_CACHE_DIR: /cache
  HINTED_REGION: ${HINTED_REGION:-}
  HINTED_SYNTHETIC_SIZE: ${HINTED_SYNTHETIC_SIZE:-}
  HINTED_SYNTHETIC_LOOKALIKES: ${HINTED_SYNTHETIC_LOOKALIKES:-}
  HINTED_SYNTHETIC_LOOKALIKE_PX: ${HINTED_SYNTHETIC_LOOKALIKE_PX:-}
  HINTED_SYNTHETIC_LOOKALIKE_AT: ${HINTED_SYNTHETIC_LOOKALIKE_AT:-}
  HINTED_SYNTHETIC_FIELDS: ${HINTED_SYNTHETIC_FIELDS:-}
  HINTED_REPEAT: ${HINTED_REPEAT:-}
  HINTED_REPEAT_DATES: ${HINTED_REPEAT_DATES:-}
  HINTED_STRETCH: ${HINTED_STRETCH:-}
  HINTED_REFLECTANCE_LOW: ${HINTED_REFLECTANCE_LOW:-}
  HINTED_REFLECTANCE_HIGH: ${HINTED_REFLECTANCE_HIGH:-}
  HINTED_GAMMA: ${HINTED_GAMMA:-}
  HINTED_PERCENTILES: ${HINTED_PERCENTILES:-}
  HINTED_WIDTH: ${HINTED_WIDTH:-}
  HINTED_HEIGHT: ${HINTED_HEIGHT:-}
  HINTED_HFOV_DEG: ${HINTED_HFOV_DEG:-}
  HINTED_ALTITUDE: ${HINTED_ALTITUDE:-}
  HINTED_MAX_INVALID: ${HINTED_MAX_INVALID:-}
  HINTED_FILTER: ${HINTED_FILTER:-}
  # the training crops' looks (photometric augmentation, synthetic clouds): off unless set
  HINTED_AUGMENT: ${HINTED_AUGMENT:-}
  HINTED_AUGMENT_PROBABILITY: ${HINTED_AUGMENT_PROBABILITY:-}
  HINTED_AUGMENT_BRIGHTNESS: ${HINTED_AUGMENT_BRIGHTNESS:-}
  HINTED_AUGMENT_CONTRAST: ${HINTED_AUGMENT_CONTRAST:-}
  HINTED_AUGMENT_GAMMA: ${HINTED_AUGMENT_GAMMA:-}
  HINTED_AUGMENT_GAMMA_PROBABILITY: ${HINTED_AUGMENT_GAMMA_PROBABILITY:-}
  HINTED_AUGMENT_CHANNEL_SPREAD: ${HINTED_AUGMENT_CHANNEL_SPREAD:-}
  HINTED_AUGMENT_SATURATION: ${HINTED_AUGMENT_SATURATION:-}
  HINTED_AUGMENT_HAZE: ${HINTED_AUGMENT_HAZE:-}
  HINTED_AUGMENT_BLUR: ${HINTED_AUGMENT_BLUR:-}
  HINTED_AUGMENT_BLUR_PROBABILITY: ${HINTED_AUGMENT_BLUR_PROBABILITY:-}
  HINTED_AUGMENT_NOISE: ${HINTED_AUGMENT_NOISE:-}
  HINTED_AUGMENT_NOISE_PROBABILITY: ${HINTED_AUGMENT_NOISE_PROBABILITY:-}
  HINTED_AUGMENT_TRANSFER: ${HINTED_AUGMENT_TRANSFER:-}
  HINTED_CLOUDS: ${HINTED_CLOUDS:-}
  HINTED_CLOUDS_COVER: ${HINTED_CLOUDS_COVER:-}
  HINTED_CLOUDS_THICKNESS: ${HINTED_CLOUDS_THICKNESS:-}
  HINTED_CLOUDS_SUN_AZIMUTH_DEG: ${HINTED_CLOUDS_SUN_AZIMUTH_DEG:-}
  HINTED_CLOUDS_SUN_ELEVATION_DEG: ${HINTED_CLOUDS_SUN_ELEVATION_DEG:-}
  HINTED_CLOUDS_HEIGHT_M: ${HINTED_CLOUDS_HEIGHT_M:-}
  HINTED_TRAIN_SEASONS: ${HINTED_TRAIN_SEASONS:-}
  HINTED_TEST_SEASONS: ${HINTED_TEST_SEASONS:-}
  HINTED_MAX_CLOUD_COVER: ${HINTED_MAX_CLOUD_COVER:-}
  HINTED_SPLIT_SEED: ${HINTED_SPLIT_SEED:-}
  HINTED_SEED: ${HINTED_SEED:-}
  # leave empty: each replica then derives a unique identity (host name, pid, nonce)
  HINTED_REPLICA_ID: ""
  HINTED_BATCH_SIZE: ${HINTED_BATCH_SIZE:-}
  HINTED_SEND_HWM: ${HINTED_SEND_HWM:-}
  HINTED_SNDBUF: ${HINTED_SNDBUF:-}
  HINTED_MAX_BATCHES: ${HINTED_MAX_BATCHES:-}
  HINTED_LOG_INTERVAL_S: ${HINTED_LOG_INTERVAL_S:-}
  HINTED_MAX_EVAL_COUNT: ${HINTED_MAX_EVAL_COUNT:-}
  HINTED_MAX_REPLY_MIB: ${HINTED_MAX_REPLY_MIB:-}
  # replicas connect to the trainer, which binds
  HINTED_STREAM_ADDRESS: ${HINTED_STREAM_ADDRESS:-tcp://trainer:5555}
  HINTED_STREAM_BIND: "false"
  # every replica answers render requests; the trainer reaches one through the service name
  HINTED_REPLY_ADDRESS: tcp://0.0.0.0:5554
  HINTED_SERVE_PREVIEW: "false"
  HINTED_PREVIEW_HOST: 127.0.0.1
  HINTED_PREVIEW_PORT: "8000"
  HINTED_PREVIEW_MAX_SIZE: ${HINTED_PREVIEW_MAX_SIZE:-}
  HINTED_PREVIEW_MAX_CONNECTIONS: ${HINTED_PREVIEW_MAX_CONNECTIONS:-}
  HINTED_PREVIEW_MAX_REQUESTS: ${HINTED_PREVIEW_MAX_REQUESTS:-}
  HINTED_PREVIEW_MAX_PER_CLIENT: ${HINTED_PREVIEW_MAX_PER_CLIENT:-}
  HINTED_PREVIEW_TIMEOUT_S: ${HINTED_PREVIEW_TIMEOUT_S:-}
  # the viewer: a runs folder inside the container (mount one to use it), and hinted-locate serve
  HINTED_RUNS: ${HINTED_RUNS:-}
  HINTED_LOCALIZE_URL: ${HINTED_LOCALIZE_URL:-}
  # CURVE encryption and authentication: set by docker-compose.curve.yml (off by default)
  HINTED_CURVE_KEYS: ${HINTED_CURVE_KEYS:-}

services:
  generator:
    build:
      context: .
      dockerfile: docker/generator.Dockerfile
      args:
        BASE: ${HINTED_GENERATOR_BASE:-python:3.11-slim}
    image: hinted-networks/generator:latest
    command: ["hinted-generator", "run"]
    environment:
      <<: *generator-env
      # /health on the replica's own loopback, for the health check
      HINTED_SERVE_PREVIEW: "true"
    volumes:
      - ./tiles:/tiles:ro
      - cache:/cache
    deploy:
      replicas: 2
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=5)"]
      interval: 30s
      timeout: 10s
      retries: 3
      # the first start on an empty cache volume builds the scene (one replica builds, the
      # others wait on the cache's lock): minutes for a large region; failures before then
      # do not count, and the first answer makes the service healthy at once
      start_period: 900s

  trainer:
    build:
      context: .
      dockerfile: docker/trainer.Dockerfile
      args:
        BASE: ${HINTED_TRAINER_BASE:-pytorch/pytorch:2.5.1-cuda12.4-cudnn9-runtime}
        # base: the base image's torch; cpu: the CPU-only build; or pip requirements
        TORCH: ${HINTED_TRAINER_TORCH:-base}
    image: hinted-networks/trainer:latest
    command: ["hinted-train"]
    # every trainer setting is a HINTED_TRAINER_* variable (hinted-train --help lists them)
    environment:
      # the model's kind; HINTED_TRAINER_MODEL is its older name, still read
      HINTED_TRAINER_OUT: /runs/${HINTED_TRAINER_KIND:-${HINTED_TRAINER_MODEL:-hinted_residual}}
      HINTED_TRAINER_KIND: ${HINTED_TRAINER_KIND:-${HINTED_TRAINER_MODEL:-hinted_residual}}
      HINTED_TRAINER_BACKBONE: ${HINTED_TRAINER_BACKBONE:-}
      HINTED_TRAINER_PRETRAINED: ${HINTED_TRAINER_PRETRAINED:-}
      HINTED_TRAINER_HIDDEN: ${HINTED_TRAINER_HIDDEN:-}
      HINTED_TRAINER_WEIGHTS: ${HINTED_TRAINER_WEIGHTS:-}
      HINTED_TRAINER_INIT: ${HINTED_TRAINER_INIT:-}
      HINTED_TRAINER_STEPS: ${HINTED_TRAINER_STEPS:-500000}
      HINTED_TRAINER_MAX_MINUTES: ${HINTED_TRAINER_MAX_MINUTES:-}
      HINTED_TRAINER_LR: ${HINTED_TRAINER_LR:-}
      HINTED_TRAINER_SEED: ${HINTED_TRAINER_SEED:-}
      HINTED_TRAINER_LOSS_WHITENED: ${HINTED_TRAINER_LOSS_WHITENED:-}
      HINTED_TRAINER_HINT_SIGMA: ${HINTED_TRAINER_HINT_SIGMA:-}
      HINTED_TRAINER_HINT_MIXTURE: ${HINTED_TRAINER_HINT_MIXTURE:-}
      HINTED_TRAINER_HINT_FLIP: ${HINTED_TRAINER_HINT_FLIP:-}
      HINTED_TRAINER_HINT_SELF: ${HINTED_TRAINER_HINT_SELF:-}
      HINTED_TRAINER_HINT_SELF_STEPS: ${HINTED_TRAINER_HINT_SELF_STEPS:-}
      HINTED_TRAINER_AUGMENT: ${HINTED_TRAINER_AUGMENT:-}
      HINTED_TRAINER_PRECISION: ${HINTED_TRAINER_PRECISION:-}
      HINTED_TRAINER_THREADS: ${HINTED_TRAINER_THREADS:-}
      HINTED_TRAINER_TENSORBOARD: ${HINTED_TRAINER_TENSORBOARD:-}
      HINTED_TRAINER_EVAL_EVERY: ${HINTED_TRAINER_EVAL_EVERY:-5000}
      HINTED_TRAINER_CHECKPOINT_EVERY: ${HINTED_TRAINER_CHECKPOINT_EVERY:-1000}
      HINTED_TRAINER_LOG_EVERY: ${HINTED_TRAINER_LOG_EVERY:-}
      HINTED_TRAINER_WHITENING_POSES: ${HINTED_TRAINER_WHITENING_POSES:-}
      # settings a restarted trainer may change from its checkpoint's (comma-separated)
      HINTED_TRAINER_CHANGE: ${HINTED_TRAINER_CHANGE:-}
      HINTED_TRAINER_MAX_BAD_STEPS: ${HINTED_TRAINER_MAX_BAD_STEPS:-}
      # one replica silent for this long: a warning, training goes on with the others
      HINTED_TRAINER_REPLICA_TIMEOUT: ${HINTED_TRAINER_REPLICA_TIMEOUT:-}
      HINTED_TRAINER_STREAM_ADDRESS: tcp://0.0.0.0:5555
      HINTED_TRAINER_EVAL_ADDRESS: tcp://generator:5554
      HINTED_TRAINER_EVAL_COUNT: ${HINTED_TRAINER_EVAL_COUNT:-}
      HINTED_TRAINER_EVAL_SEED: ${HINTED_TRAINER_EVAL_SEED:-}
      # generators are services here, not local processes
      HINTED_TRAINER_GENERATORS: "0"
      HINTED_TRAINER_GENERATOR_ARG: ""
      # no batch at all for this long: the trainer stops and says so
      HINTED_TRAINER_TIMEOUT: ${HINTED_TRAINER_TIMEOUT:-600}
      HINTED_TRAINER_MAX_FRAME_MIB: ${HINTED_TRAINER_MAX_FRAME_MIB:-}
      # the trainer's CURVE key folder: set by docker-compose.curve.yml (off by default)
      HINTED_TRAINER_CURVE_KEYS: ${HINTED_TRAINER_CURVE_KEYS:-}
      # posed images instead of the stream (a folder mounted into the container; README)
      HINTED_TRAINER_DATASET: ${HINTED_TRAINER_DATASET:-}
      HINTED_TRAINER_BATCH_SIZE: ${HINTED_TRAINER_BATCH_SIZE:-}
      HINTED_TRAINER_IMAGE_SIZE: ${HINTED_TRAINER_IMAGE_SIZE:-}
      HINTED_TRAINER_RESIZE: ${HINTED_TRAINER_RESIZE:-}
      HINTED_TRAINER_DATASET_WORKERS: ${HINTED_TRAINER_DATASET_WORKERS:-}
      HINTED_TRAINER_START: ${HINTED_TRAINER_START:-}
      HINTED_TRAINER_TOL: ${HINTED_TRAINER_TOL:-}
      HINTED_TRAINER_MAX_ITER: ${HINTED_TRAINER_MAX_ITER:-}
      HINTED_TRAINER_HINTS: ${HINTED_TRAINER_HINTS:-}
      HINTED_TRAINER_CHOOSE: ${HINTED_TRAINER_CHOOSE:-}
      HINTED_TRAINER_UNIFORM_BOUNDS: ${HINTED_TRAINER_UNIFORM_BOUNDS:-}
      HINTED_TRAINER_UNIFORM_ALTITUDE: ${HINTED_TRAINER_UNIFORM_ALTITUDE:-}
      HINTED_TRAINER_INFORMED_SIGMA: ${HINTED_TRAINER_INFORMED_SIGMA:-}
      HINTED_TRAINER_INFORMED_HEADING: ${HINTED_TRAINER_INFORMED_HEADING:-}
      HINTED_TRAINER_DEVICE: ${HINTED_TRAINER_DEVICE:-}
    volumes:
      - runs:/runs
    depends_on:
      - generator
    # a restarted trainer resumes from /runs/<model>/checkpoint.pt
    restart: on-failure
    healthcheck:
      test: ["CMD-SHELL", "test -f $${HINTED_TRAINER_OUT}/train_log.csv"]
      interval: 60s
      timeout: 10s
      retries: 3
      start_period: 900s

  preview:
    image: hinted-networks/generator:latest
    command: ["hinted-generator", "preview"]
    environment:
      <<: *generator-env
      HINTED_PREVIEW_HOST: 0.0.0.0
    ports:
      - "127.0.0.1:${PREVIEW_PORT:-8000}:8000"
    volumes:
      - ./tiles:/tiles:ro
      - cache:/cache
    depends_on:
      - generator
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=5)"]
      interval: 30s
      timeout: 10s
      retries: 3
      # the first start on an empty cache volume builds the scene (one replica builds, the
      # others wait on the cache's lock): minutes for a large region; failures before then
      # do not count, and the first answer makes the service healthy at once
      start_period: 900s

volumes:
  cache:
  runs:
