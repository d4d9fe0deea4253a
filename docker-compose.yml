# The study server and PostgreSQL.
#   ADMIN_TOKEN=$(openssl rand -hex 24) docker compose up --build
# Videos are rendered into the "media" volume on the first start; the database
# lives in the "pgdata" volume, the pseudonym key and other files in "data".
services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: clear
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-clear}
      POSTGRES_DB: clear_study
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U clear -d clear_study"]
      interval: 2s
      timeout: 5s
      retries: 30

  app:
    build:
      context: .
      dockerfile: app/Dockerfile
    depends_on:
      db:
        condition: service_healthy
    environment:
      DATABASE_URL: postgresql+psycopg://clear:${POSTGRES_PASSWORD:-clear}@db:5432/clear_study
      ENVIRONMENT: ${ENVIRONMENT:-production}
      ADMIN_TOKEN: ${ADMIN_TOKEN:?set ADMIN_TOKEN to a long random secret}
      PSEUDONYM_SECRET: ${PSEUDONYM_SECRET:-}
      DATA_DIR: /data
      MEDIA_DIR: /media
    ports:
      - "${PORT:-8000}:8000"
    volumes:
      - media:/media
      - data:/data

volumes:
  pgdata:
  media:
  data:
