# Service configuration, as environment variables (see ServeConfig in src/server/config.rs).
# RACELINE_WORKERS must match the Deployment's CPU request: one worker per requested core.
apiVersion: v1
kind: ConfigMap
metadata:
  name: raceline
  labels:
    app.kubernetes.io/name: raceline
data:
  RACELINE_HTTP: "0.0.0.0:8080"
  RACELINE_GRPC: "0.0.0.0:50051"
  RACELINE_WORKERS: "2"
  RACELINE_QUEUE: "4"
  # below RACELINE_DRAIN_TIMEOUT_S, itself below the Deployment's 30 s grace period
  RACELINE_JOB_TIMEOUT_MS: "20000"
  RACELINE_DRAIN_TIMEOUT_S: "25"
  # The memory budgets, with the jobs' working memory, must fit the Deployment's 1 GiB limit:
  # results cached, answers being sent (both wires and sweeps; an unread answer of an evicted
  # result is charged here) and request bodies being received (a gRPC call is charged 16 KiB for
  # its own state on top, first here, then in the answers); unfinished REST request heads add at
  # most 64 KiB on each of the 1024 connections (64 MiB), and gRPC bytes no call has read yet at
  # most 128 KiB on each of the 1024 gRPC connections (128 MiB). Clients that read nothing of 55 MB
  # answers, one after another, held a replica at a 779 MiB peak with these
  # (docs/hostile-clients.md). /metrics shows both sides: the budgets' raceline_*_bytes gauges
  # and the process's process_resident_memory_bytes.
  RACELINE_CACHE_MB: "256"
  RACELINE_MAX_ANSWER_MB: "256"
  RACELINE_MAX_BUFFERED_MB: "64"
  RACELINE_MAX_BODY_MB: "8"
  # an answer its client takes more slowly than this (KiB/s, on average, past the idle
  # timeout) is cut, so that slow readers cannot keep RACELINE_MAX_ANSWER_MB held
  RACELINE_MIN_ANSWER_RATE_KIB_S: "128"
  # each running sweep holds its variants (up to 6.4 MB for 100 000): 8 stay far inside the
  # Deployment's 1 GiB memory limit
  RACELINE_MAX_SWEEPS: "8"
  RACELINE_SWEEP_TIMEOUT_S: "300"
  RACELINE_LOG_JSON: "true"
  RUST_LOG: "info"
