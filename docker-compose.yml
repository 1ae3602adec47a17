# API server + Ray head + N Ray workers sharing one artefact volume.
#   SCOTS_TOKEN=... docker compose up --scale ray-worker=3
# The server joins the cluster through RAY_ADDRESS; every task reads and writes under /data, so all
# containers mount the same volume at the same path.
services:
  ray-head:
    build: {context: ., dockerfile: docker/Dockerfile}
    command: ray start --head --port=6379 --num-cpus=0 --disable-usage-stats --block
    volumes: [scots-data:/data]
    shm_size: 2g

  ray-worker:
    build: {context: ., dockerfile: docker/Dockerfile}
    command: ray start --address=ray-head:6379 --disable-usage-stats --block
    depends_on: [ray-head]
    volumes: [scots-data:/data]
    shm_size: 2g
    deploy: {replicas: 2}

  api:
    build: {context: ., dockerfile: docker/Dockerfile}
    command: scots serve --host 0.0.0.0 --port 8000
    depends_on: [ray-head]
    environment:
      RAY_ADDRESS: ray-head:6379
      SCOTS_DATA_DIR: /data
      SCOTS_TOKEN: ${SCOTS_TOKEN:?set SCOTS_TOKEN}
    ports: ["8000:8000"]
    volumes: [scots-data:/data]

volumes:
  scots-data:
