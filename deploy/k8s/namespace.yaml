apiVersion: v1
kind: Namespace
metadata:
  name: chorus
  labels:
    # Reject pods that are not non-root, capability-free and seccomp-confined.
    pod-security.kubernetes.io/enforce: restricted
