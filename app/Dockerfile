# The study server image (used by docker-compose.yml at the top level).
# EGL and OSMesa let MuJoCo render the videos headless at start-up.
FROM python:3.11-slim

RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libgl1 libosmesa6 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /srv/clear-study
COPY . .
RUN pip install --no-cache-dir -e ".[postgres]"

ENV DATA_DIR=/data \
    MEDIA_DIR=/media \
    MUJOCO_GL=egl \
    PYTHONUNBUFFERED=1
EXPOSE 8000
CMD ["clear-study", "serve", "--host", "0.0.0.0", "--port", "8000"]
