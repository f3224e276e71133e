"""HTTP routers, one per resource: health/metrics, the v1 models API, the v2 inference protocol."""
