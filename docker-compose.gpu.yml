# The trainer on a GPU: docker compose -f docker-compose.yml -f docker-compose.gpu.yml up
# (a plain reservation in docker-compose.yml would make `docker compose up` fail on a CPU host).
services:
  trainer:
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
