# flow workers: consume the `flow` queue, one chunk at a time.
apiVersion: apps/v1
kind: Deployment
metadata: {name: hoi-flow, labels: {app: hoi, component: flow}}
spec:
  replicas: 1
  selector: {matchLabels: {app: hoi, component: flow}}
  template:
    metadata:
      labels: {app: hoi, component: flow}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9100"}
    spec:
      terminationGracePeriodSeconds: 60
      containers:
        - name: flow
          image: hoi-amodal:latest
          command: ["celery", "-A", "services.flow.tasks", "worker", "-Q", "flow", "-c", "1", "--without-gossip", "--without-mingle", "-l", "info"]
          envFrom: [{configMapRef: {name: hoi-config}}, {secretRef: {name: hoi-s3}}]
          env: [{name: HOI_METRICS_PORT, value: "9100"}, {name: HOI_MODELS_DIR, value: /models}]
          volumeMounts: [{name: models, mountPath: /models, readOnly: true}]
          ports: [{name: metrics, containerPort: 9100}]
          resources: {requests: {cpu: "1", memory: 2Gi}, limits: {memory: 2Gi}}
      # the weights of the learned backends, the same for every replica (jobs name them as KIND:/models/NAME)
      volumes: [{name: models, persistentVolumeClaim: {claimName: hoi-models, readOnly: true}}]
---
# scale flow workers on the length of their Redis list (KEDA)
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata: {name: hoi-flow, labels: {app: hoi, component: flow}}
spec:
  scaleTargetRef: {name: hoi-flow}
  minReplicaCount: 1
  maxReplicaCount: 8
  triggers:
    - type: redis
      metadata: {address: "redis:6379", databaseIndex: "0", listName: flow, listLength: "2"}
---
# memory workers: consume the `memory` queue: one task a job, the clip's shape memory (a reduce between flow and
# masking; it reads the whole clip's masks and frames, so it gets more memory than a chunk worker).
apiVersion: apps/v1
kind: Deployment
metadata: {name: hoi-memory, labels: {app: hoi, component: memory}}
spec:
  replicas: 1
  selector: {matchLabels: {app: hoi, component: memory}}
  template:
    metadata:
      labels: {app: hoi, component: memory}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9100"}
    spec:
      terminationGracePeriodSeconds: 60
      containers:
        - name: memory
          image: hoi-amodal:latest
          command: ["celery", "-A", "services.memory.tasks", "worker", "-Q", "memory", "-c", "1", "--without-gossip", "--without-mingle", "-l", "info"]
          envFrom: [{configMapRef: {name: hoi-config}}, {secretRef: {name: hoi-s3}}]
          env: [{name: HOI_METRICS_PORT, value: "9100"}, {name: HOI_MODELS_DIR, value: /models}]
          volumeMounts: [{name: models, mountPath: /models, readOnly: true}]
          ports: [{name: metrics, containerPort: 9100}]
          resources: {requests: {cpu: "1", memory: 3Gi}, limits: {memory: 3Gi}}
      # the weights of the learned backends, the same for every replica (jobs name them as KIND:/models/NAME)
      volumes: [{name: models, persistentVolumeClaim: {claimName: hoi-models, readOnly: true}}]
---
# scale memory workers on the length of their Redis list (KEDA)
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata: {name: hoi-memory, labels: {app: hoi, component: memory}}
spec:
  scaleTargetRef: {name: hoi-memory}
  minReplicaCount: 1
  maxReplicaCount: 8
  triggers:
    - type: redis
      metadata: {address: "redis:6379", databaseIndex: "0", listName: memory, listLength: "2"}
---
# masking workers: consume the `masking` queue, one chunk at a time.
apiVersion: apps/v1
kind: Deployment
metadata: {name: hoi-masking, labels: {app: hoi, component: masking}}
spec:
  replicas: 1
  selector: {matchLabels: {app: hoi, component: masking}}
  template:
    metadata:
      labels: {app: hoi, component: masking}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9100"}
    spec:
      terminationGracePeriodSeconds: 60
      containers:
        - name: masking
          image: hoi-amodal:latest
          command: ["celery", "-A", "services.masking.tasks", "worker", "-Q", "masking", "-c", "1", "--without-gossip", "--without-mingle", "-l", "info"]
          envFrom: [{configMapRef: {name: hoi-config}}, {secretRef: {name: hoi-s3}}]
          env: [{name: HOI_METRICS_PORT, value: "9100"}, {name: HOI_MODELS_DIR, value: /models}]
          volumeMounts: [{name: models, mountPath: /models, readOnly: true}]
          ports: [{name: metrics, containerPort: 9100}]
          resources: {requests: {cpu: "1", memory: 2Gi}, limits: {memory: 2Gi}}
      # the weights of the learned backends, the same for every replica (jobs name them as KIND:/models/NAME)
      volumes: [{name: models, persistentVolumeClaim: {claimName: hoi-models, readOnly: true}}]
---
# scale masking workers on the length of their Redis list (KEDA)
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata: {name: hoi-masking, labels: {app: hoi, component: masking}}
spec:
  scaleTargetRef: {name: hoi-masking}
  minReplicaCount: 1
  maxReplicaCount: 8
  triggers:
    - type: redis
      metadata: {address: "redis:6379", databaseIndex: "0", listName: masking, listLength: "2"}
---
# inpainting workers: consume the `inpainting` queue, one chunk at a time.
# inpainting and reconstruction are the stages that want GPUs once learned backends run there:
# add nvidia.com/gpu: 1 to limits and a node selector for GPU nodes.
apiVersion: apps/v1
kind: Deployment
metadata: {name: hoi-inpainting, labels: {app: hoi, component: inpainting}}
spec:
  replicas: 1
  selector: {matchLabels: {app: hoi, component: inpainting}}
  template:
    metadata:
      labels: {app: hoi, component: inpainting}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9100"}
    spec:
      terminationGracePeriodSeconds: 60
      containers:
        - name: inpainting
          image: hoi-amodal:latest
          command: ["celery", "-A", "services.inpainting.tasks", "worker", "-Q", "inpainting", "-c", "1", "--without-gossip", "--without-mingle", "-l", "info"]
          envFrom: [{configMapRef: {name: hoi-config}}, {secretRef: {name: hoi-s3}}]
          env: [{name: HOI_METRICS_PORT, value: "9100"}, {name: HOI_MODELS_DIR, value: /models}]
          volumeMounts: [{name: models, mountPath: /models, readOnly: true}]
          ports: [{name: metrics, containerPort: 9100}]
          resources: {requests: {cpu: "1", memory: 4Gi}, limits: {memory: 4Gi}}
      # the weights of the learned backends, the same for every replica (jobs name them as KIND:/models/NAME)
      volumes: [{name: models, persistentVolumeClaim: {claimName: hoi-models, readOnly: true}}]
---
# scale inpainting workers on the length of their Redis list (KEDA)
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata: {name: hoi-inpainting, labels: {app: hoi, component: inpainting}}
spec:
  scaleTargetRef: {name: hoi-inpainting}
  minReplicaCount: 1
  maxReplicaCount: 16
  triggers:
    - type: redis
      metadata: {address: "redis:6379", databaseIndex: "0", listName: inpainting, listLength: "2"}
---
# reconstruction workers: consume the `reconstruction` queue, one chunk at a time.
apiVersion: apps/v1
kind: Deployment
metadata: {name: hoi-reconstruction, labels: {app: hoi, component: reconstruction}}
spec:
  replicas: 1
  selector: {matchLabels: {app: hoi, component: reconstruction}}
  template:
    metadata:
      labels: {app: hoi, component: reconstruction}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9100"}
    spec:
      terminationGracePeriodSeconds: 60
      containers:
        - name: reconstruction
          image: hoi-amodal:latest
          command: ["celery", "-A", "services.reconstruction.tasks", "worker", "-Q", "reconstruction", "-c", "1", "--without-gossip", "--without-mingle", "-l", "info"]
          envFrom: [{configMapRef: {name: hoi-config}}, {secretRef: {name: hoi-s3}}]
          env: [{name: HOI_METRICS_PORT, value: "9100"}, {name: HOI_MODELS_DIR, value: /models}]
          volumeMounts: [{name: models, mountPath: /models, readOnly: true}]
          ports: [{name: metrics, containerPort: 9100}]
          resources: {requests: {cpu: "1", memory: 4Gi}, limits: {memory: 4Gi}}
      # the weights of the learned backends, the same for every replica (jobs name them as KIND:/models/NAME)
      volumes: [{name: models, persistentVolumeClaim: {claimName: hoi-models, readOnly: true}}]
---
# scale reconstruction workers on the length of their Redis list (KEDA)
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata: {name: hoi-reconstruction, labels: {app: hoi, component: reconstruction}}
spec:
  scaleTargetRef: {name: hoi-reconstruction}
  minReplicaCount: 1
  maxReplicaCount: 4
  triggers:
    - type: redis
      metadata: {address: "redis:6379", databaseIndex: "0", listName: reconstruction, listLength: "2"}
