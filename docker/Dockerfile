# One image for the API server, the Ray head and the Ray workers.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libgl1 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY requirements.lock pyproject.toml README.md alembic.ini ./
COPY scots_core scots_core
COPY workers workers
COPY service service
COPY migrations migrations
RUN pip install --no-cache-dir -r requirements.lock && pip install --no-cache-dir --no-deps -e .
ENV MUJOCO_GL=egl PYTHONUNBUFFERED=1
