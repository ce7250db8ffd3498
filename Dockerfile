# magician-service on a CUDA-capable base. Build: docker build -t magician-service .
# Run:   docker run --gpus all -p 7447:7447 --memory 16g -v magician-state:/var/lib/magician magician-service
#   --memory sets the container's cgroup limit; the daemon's memory budget defaults to 90% of it
#   (or pass --max-memory). The named volume keeps the session journal (--state-dir), so sessions
#   survive a crash, a restart or a new image. A Zenoh config (TLS, access control,
#   docs/zenoh/SECURITY.md) is mounted read-only and named on the command line:
#   docker run ... -v "$PWD/zenoh:/etc/magician/zenoh:ro" magician-service \
#       --zenoh-config /etc/magician/zenoh/acl-daemon.json5 --state-dir /var/lib/magician
# The base image ships Python, a CUDA build of torch and the CUDA runtime, so nothing heavy is
# compiled here; the container also runs on a machine without a GPU (--device auto picks the CPU).
FROM pytorch/pytorch:2.5.1-cuda12.4-cudnn9-runtime

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/magician
COPY pyproject.toml README.md ./
COPY schemas ./schemas
COPY client ./client
COPY service ./service
COPY simulator ./simulator
COPY training ./training
COPY docker/requirements.txt ./docker/requirements.txt
# torch comes from the base image; pinned requirements add the rest, then the package itself.
RUN pip install --requirement docker/requirements.txt \
    && pip install --no-deps . \
    && useradd --create-home --uid 1000 --shell /usr/sbin/nologin magician \
    && mkdir -p /var/lib/magician /etc/magician/zenoh \
    && chown magician /var/lib/magician \
    && chmod 0700 /var/lib/magician

USER 1000
EXPOSE 7447/tcp
# The session journal: keep it on a volume, or sessions die with the container.
VOLUME ["/var/lib/magician"]

# alive == the daemon answers `health` over Zenoh within 5 s.
HEALTHCHECK --interval=30s --timeout=10s --start-period=30s --retries=3 \
    CMD ["python", "-m", "magician.client", "health", "--connect", "tcp/127.0.0.1:7447", "--timeout", "5"]

ENTRYPOINT ["magician-service"]
# Listen on every interface inside the container; publish the port with -p to reach it.
CMD ["--listen", "tcp/0.0.0.0:7447", "--device", "auto", "--state-dir", "/var/lib/magician"]
