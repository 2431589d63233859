# syntax=docker/dockerfile:1
#
# One image for every process of the mesh: the Zenoh router, the simulator, the camera
# agents and the evaluator; the subcommand picks the role:
#
#   docker build -f deploy/Dockerfile -t ommatidia .       # from the repository root
#   docker run --rm ommatidia router --listen tcp/0.0.0.0:7447
#   docker run --rm -e OMMATIDIA_CONNECT=tcp/ROUTER:7447 ommatidia camera street-busy --id cam1
#
# The build context is the repository root (compose.yaml says `context: ..`).  Only the
# files the package needs are copied, so the context needs no .dockerignore at the root
# (deploy/Dockerfile.dockerignore keeps BuildKit from even sending .venv and .git).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# torch is pinned to 2.13.0 in pyproject.toml.  From PyPI that pin resolves to the CUDA
# build (several GB).  For a CPU-only image install the CPU wheel first, e.g.
#   docker build --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cpu ...
# `pip install .` below then keeps it: 2.13.0+cpu satisfies ==2.13.0.
ARG TORCH_INDEX=""
RUN if [ -n "$TORCH_INDEX" ]; then \
        pip install --no-cache-dir --index-url "$TORCH_INDEX" "torch==2.13.0"; \
    fi

WORKDIR /src
COPY pyproject.toml README.md ./
COPY protocol ./protocol
COPY camera_agent ./camera_agent
COPY drone_agent ./drone_agent
COPY sim_bridge ./sim_bridge
COPY services ./services
RUN pip install --no-cache-dir . \
    && ommatidia --help > /dev/null

# Run as a dedicated unprivileged user; /data is where the evaluator writes its results
# (compose mounts a volume there, which takes this ownership when first created).
RUN useradd --system --create-home --uid 10001 --user-group ommatidia \
    && mkdir -p /data \
    && chown ommatidia:ommatidia /data
USER ommatidia
WORKDIR /data

# The router's default port (`ommatidia router --listen tcp/0.0.0.0:7447`).
EXPOSE 7447

ENTRYPOINT ["ommatidia"]
CMD ["--help"]
