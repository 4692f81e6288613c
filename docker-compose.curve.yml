# CURVE encryption and authentication between the generators and the trainer, for replicas on
# an untrusted network (see the README, "Past one machine"). First make the keys:
#
#   hinted-farm keys ./keys        # ./keys/trainer and ./keys/generator (HINTED_KEYS: elsewhere)
#   docker compose -f docker-compose.yml -f docker-compose.curve.yml up
#
# The secret key files are mode 600: make them readable by the images' user (uid 1000),
# e.g. `sudo chown -R 1000 ./keys`. The preview speaks HTTP only and needs no keys.
services:
  generator:
    environment:
      HINTED_CURVE_KEYS: /keys
    volumes:
      - ${HINTED_KEYS:-./keys}/generator:/keys:ro

  trainer:
    environment:
      HINTED_TRAINER_CURVE_KEYS: /keys
    volumes:
      - ${HINTED_KEYS:-./keys}/trainer:/keys:ro
