# KubeRay: a zenoh router and a RayJob that runs `csaot train` on a fresh Ray cluster, then tears it down.
#   kubectl apply -f cluster/kuberay-rayjob.yaml     # needs the KubeRay operator (helm install kuberay-operator)
#   kubectl logs -f job/csaot-train                  # the driver's output (the submitter pod)
#   kubectl delete -f cluster/kuberay-rayjob.yaml
# The image is built from cluster/Dockerfile and pushed to a registry your cluster can pull from.
# zenoh: a router Deployment behind a Service with a stable name (the Ray head's pod name is not
# known in advance); the driver's router and every worker and learner connect to it.
# MLflow: the driver writes to tracking.uri, here an MLflow server in the cluster (mlflow server
# --host 0.0.0.0 --backend-store-uri postgresql://...); a SQLite file would die with the head pod.
apiVersion: v1
kind: ConfigMap
metadata:
  name: csaot-zenoh-router
data:
  # Identical to cluster/zenoh/router.json5 (tests/test_cluster.py keeps them in sync).
  router.json5: |
    // zenoh router for a csaot_dist cluster: run it on one host all workers can reach (the Ray head),
    //   zenohd -c cluster/zenoh/router.json5
    // then train with  --set 'transport.connect=["tcp/<router-host>:7447"]'
    // The driver's own router connects to it, and every rollout worker and learner connects to it as a
    // client, so only this one port (7447) must be open between the hosts. See cluster/README.md.
    {
      mode: "router",
      listen: { endpoints: ["tcp/0.0.0.0:7447"] },
      connect: { endpoints: [] },
      // No multicast discovery: members are told where the router is, nothing else joins by accident.
      scouting: { multicast: { enabled: false } },
      transport: {
        link: {
          // Trajectory fragments are a few MB: keep zenoh's reassembly limit at csaot's
          // transport.max_payload_bytes (64 MiB) plus 1 MiB of framing headroom, as the Bus does.
          rx: { max_message_size: 68157440 },
        },
      },
      // TLS between hosts (optional): listen on "tls/0.0.0.0:7447" above, connect with tls/..., and
      // give every member the client side through transport.zenoh_config.
      //   transport: { link: { tls: { listen_private_key: "/etc/zenoh/key.pem",
      //                                listen_certificate: "/etc/zenoh/cert.pem" } } },
    }
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: csaot-zenoh
spec:
  replicas: 1
  selector:
    matchLabels: {app: csaot-zenoh}
  template:
    metadata:
      labels: {app: csaot-zenoh}
    spec:
      containers:
        - name: zenohd
          # Use the zenohd release matching the eclipse-zenoh Python package (1.x) the image installs.
          image: eclipse/zenoh:1.10.2
          args: ["-c", "/etc/zenoh/router.json5"]
          ports:
            - {containerPort: 7447, name: zenoh}
          volumeMounts:
            - {name: config, mountPath: /etc/zenoh}
          resources:
            requests: {cpu: "1", memory: 512Mi}
            limits: {cpu: "2", memory: 1Gi}
      volumes:
        - name: config
          configMap: {name: csaot-zenoh-router}
---
apiVersion: v1
kind: Service
metadata:
  name: csaot-zenoh
spec:
  selector: {app: csaot-zenoh}
  ports:
    - {name: zenoh, port: 7447, targetPort: 7447}
---
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: csaot-train
spec:
  # Runs on the Ray head; the same command as on a laptop, plus the cluster's address and endpoints.
  # transport.insecure: the zenoh router above is a plain-TCP Service inside this namespace, so its pods
  # are trusted; on a shared cluster give the router TLS and access control (router.json5's comments)
  # and connect with tls/ instead (docs/reliability.md, "Security").
  entrypoint: >-
    csaot train --config configs/csaot_complex.yaml --address auto --no-progress
    --set 'transport.connect=["tcp/csaot-zenoh:7447"]' --set transport.insecure=true
    --set runtime.num_workers=12
    --set tracking.uri=http://mlflow.mlflow.svc.cluster.local:5000
  submissionMode: K8sJobMode
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 300
  rayClusterSpec:
    headGroupSpec:
      # The head runs the driver and the four learners (4 × runtime.learner_cpus = 1 CPU).
      rayStartParams: {num-cpus: "2"}
      template:
        spec:
          containers:
            - name: ray-head
              image: ghcr.io/YOUR_ORG/csaot-dist:latest
              ports:
                - {containerPort: 6379, name: gcs-server}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 10001, name: client}
              resources:
                requests: {cpu: "2", memory: 8Gi}
                limits: {cpu: "2", memory: 8Gi}
    workerGroupSpecs:
      # Rollout workers: runtime.worker_cpus = 0.5 each, so 4 CPUs hold 8 of them; Ray spreads them.
      - groupName: rollout
        replicas: 3
        minReplicas: 3
        maxReplicas: 3
        rayStartParams: {num-cpus: "4"}
        template:
          spec:
            containers:
              - name: ray-worker
                image: ghcr.io/YOUR_ORG/csaot-dist:latest
                resources:
                  requests: {cpu: "4", memory: 8Gi}
                  limits: {cpu: "4", memory: 8Gi}
