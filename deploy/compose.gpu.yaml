# The trainer on the host's NVIDIA GPU (needs the NVIDIA Container Toolkit and the CUDA image,
# deploy/build-images.sh --torch-variant cuda --tag cuda):
#   docker compose -f deploy/compose.yaml -f deploy/compose.gpu.yaml up -d
services:
  trainer:
    image: pushgen-trainer:${PUSHGEN_TRAINER_TAG:-cuda}
    environment:
      PUSHGEN_DEVICE: cuda
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
