# depfusion image: the package with the exact versions of constraints.txt (the lock `make test` uses;
# `make lock` refreshes it from pyproject.toml's ranges), bokeh (for the dask dashboard) among them.
# The same image runs the scheduler, the workers and `depfusion run`.
#
# Build from the repository root (the context must hold pyproject.toml):
#   docker build -f deploy/Dockerfile -t depfusion:0.1.0 .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
COPY pyproject.toml README.md constraints.txt ./
COPY storage/ storage/
COPY workers/ workers/
COPY service/ service/
COPY depfusion/ depfusion/

# `.` installs depfusion and its [project].dependencies at the versions of constraints.txt
# (bokeh among them: it serves the dashboard on port 8787).
RUN pip install -c constraints.txt . \
    && useradd --create-home --uid 1000 depfusion \
    && mkdir -p /data \
    && chown depfusion:depfusion /data

# Stores and scenes live on a shared volume mounted here (a named volume, a PVC, NFS).
VOLUME ["/data"]
WORKDIR /data
USER depfusion

# 8786: scheduler comm, 8787: scheduler dashboard
EXPOSE 8786 8787
CMD ["depfusion", "--help"]
