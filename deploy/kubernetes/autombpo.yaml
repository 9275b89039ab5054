# AutoMBPO on Kubernetes: zenohd (Deployment + Service), the learner (StatefulSet
# with a volume for its run dir) and workers with env servers beside them
# (Deployment, N replicas). Build an image with the project at /opt/autombpo
# (make setup; then `cargo build --release`) and set it below.
apiVersion: v1
kind: Namespace
metadata:
  name: autombpo
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: zenohd-config
  namespace: autombpo
data:
  router.json5: |
    { mode: "router", listen: { endpoints: ["tcp/0.0.0.0:7447"] }, scouting: { multicast: { enabled: false } } }
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: zenohd
  namespace: autombpo
spec:
  replicas: 1
  selector: { matchLabels: { app: zenohd } }
  template:
    metadata: { labels: { app: zenohd } }
    spec:
      containers:
        - name: zenohd
          image: eclipse/zenoh:1.10.2
          args: ["--config", "/etc/zenohd/router.json5"]
          ports: [{ containerPort: 7447 }]
          resources:
            requests: { cpu: "500m", memory: 256Mi }
            limits: { cpu: "2", memory: 1Gi }
          volumeMounts: [{ name: config, mountPath: /etc/zenohd }]
      volumes: [{ name: config, configMap: { name: zenohd-config } }]
---
apiVersion: v1
kind: Service
metadata:
  name: zenohd
  namespace: autombpo
spec:
  selector: { app: zenohd }
  ports: [{ port: 7447, targetPort: 7447, protocol: TCP }]
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
  namespace: autombpo
spec:
  serviceName: learner
  replicas: 1
  selector: { matchLabels: { app: learner } }
  template:
    metadata: { labels: { app: learner } }
    spec:
      containers:
        - name: learner
          image: registry.example/autombpo:latest
          command: ["/bin/sh", "-c"]
          # Resume when the volume already holds the run (a restarted pod).
          args:
            - >-
              if [ -f /runs/main/state.json ]; then
              exec /opt/autombpo/target/release/autombpo-learner train --resume /runs/main --zenoh-mode client -e tcp/zenohd:7447;
              else
              exec /opt/autombpo/target/release/autombpo-learner train --preset paper-hopper --run main --run-dir /runs/main --zenoh-mode client -e tcp/zenohd:7447;
              fi
          resources:
            requests: { cpu: "1", memory: 2Gi }
            limits: { cpu: "2", memory: 4Gi }
          volumeMounts: [{ name: runs, mountPath: /runs }]
  volumeClaimTemplates:
    - metadata: { name: runs }
      spec:
        accessModes: ["ReadWriteOnce"]
        resources: { requests: { storage: 20Gi } }
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: worker
  namespace: autombpo
spec:
  replicas: 10
  selector: { matchLabels: { app: worker } }
  template:
    metadata: { labels: { app: worker } }
    spec:
      containers:
        - name: env-server
          image: registry.example/autombpo:latest
          command: ["/opt/autombpo/.venv/bin/autombpo-env-server", "--mode", "client", "--connect", "tcp/zenohd:7447"]
          resources:
            requests: { cpu: "1", memory: 1Gi }
            limits: { cpu: "1", memory: 2Gi }
        - name: worker
          image: registry.example/autombpo:latest
          # One MBPO slot: a paper-hopper instance peaks under 2 GiB and keeps 2 cores busy.
          command: ["/opt/autombpo/target/release/autombpo-worker", "--run", "main", "--zenoh-mode", "client",
                    "--connect", "tcp/zenohd:7447", "--slots", "1", "--threads", "2"]
          resources:
            requests: { cpu: "2", memory: 2560Mi }
            limits: { cpu: "2", memory: 4Gi }
