# Settings of every hoi process (see services/settings.py). S3 credentials come from a Secret you create:
#   kubectl create secret generic hoi-s3 --from-literal=AWS_ACCESS_KEY_ID=... --from-literal=AWS_SECRET_ACCESS_KEY=...
apiVersion: v1
kind: ConfigMap
metadata: {name: hoi-config, labels: {app: hoi}}
data:
  HOI_REDIS_URL: redis://redis:6379/0
  S3_ENDPOINT_URL: http://minio:9000
  S3_PUBLIC_ENDPOINT_URL: https://s3.example.com
  S3_BUCKET: hoi
  AWS_DEFAULT_REGION: us-east-1
  HOI_CHUNK_SIZE: "32"
  OMP_NUM_THREADS: "1"
---
apiVersion: apps/v1
kind: Deployment
metadata: {name: redis, labels: {app: hoi, component: redis}}
spec:
  replicas: 1
  strategy: {type: Recreate}  # one Redis on its volume at a time
  selector: {matchLabels: {app: hoi, component: redis}}
  template:
    metadata: {labels: {app: hoi, component: redis}}
    spec:
      containers:
        - name: redis
          image: redis:7-alpine
          # the append-only file on a volume: a restart keeps the jobs, their leases and their queued chunks
          args: ["--save", "", "--appendonly", "yes", "--appendfsync", "everysec", "--dir", "/data"]
          ports: [{containerPort: 6379}]
          volumeMounts: [{name: data, mountPath: /data}]
      volumes: [{name: data, persistentVolumeClaim: {claimName: hoi-redis}}]
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata: {name: hoi-redis, labels: {app: hoi}}
spec:
  accessModes: [ReadWriteOnce]
  resources: {requests: {storage: 1Gi}}
---
apiVersion: v1
kind: Service
metadata: {name: redis, labels: {app: hoi}}
spec:
  selector: {app: hoi, component: redis}
  ports: [{port: 6379, targetPort: 6379}]
