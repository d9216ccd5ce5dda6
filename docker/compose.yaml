# docker compose -f docker/compose.yaml up -d   (from the repository root)
services:
  strategist:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "8000:8000"
    environment:
      STRATEGIST_WRITE_TOKEN: ${STRATEGIST_WRITE_TOKEN:?set STRATEGIST_WRITE_TOKEN}
      STRATEGIST_READ_TOKEN: ${STRATEGIST_READ_TOKEN:?set STRATEGIST_READ_TOKEN}
      STRATEGIST_LOG_DIR: /data/logs
    volumes:
      - strategist-logs:/data
    restart: unless-stopped
volumes:
  strategist-logs:
