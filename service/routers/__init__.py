"""One router per resource: plan (POST /plan), models (GET /models), catalog (GET /robots,
GET /scenes), health (GET /health, GET /metrics). Shared state and dependency aliases live in `deps`."""
