# CPU image: the service with the shipped checkpoints on port 8000.
FROM python:3.11-slim
WORKDIR /app
ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1
RUN pip install --index-url https://download.pytorch.org/whl/cpu "torch>=2.4,<3"
COPY pyproject.toml README.md ./
COPY models ./models
COPY service ./service
COPY bench/*.py ./bench/
COPY clients ./clients
RUN pip install . ./clients
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/ready', timeout=2).status == 200 else 1)"
CMD ["flowmp", "serve", "--host", "0.0.0.0", "--port", "8000"]
