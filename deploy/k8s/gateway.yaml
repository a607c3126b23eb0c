apiVersion: apps/v1
kind: Deployment
metadata: {name: hoi-gateway, labels: {app: hoi, component: gateway}}
spec:
  replicas: 2
  selector: {matchLabels: {app: hoi, component: gateway}}
  template:
    metadata:
      labels: {app: hoi, component: gateway}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "8000"}
    spec:
      containers:
        - name: gateway
          image: hoi-amodal:latest
          command: ["uvicorn", "services.gateway.app:app", "--host", "0.0.0.0", "--port", "8000"]
          envFrom: [{configMapRef: {name: hoi-config}}, {secretRef: {name: hoi-s3}}]
          ports: [{name: http, containerPort: 8000}]
          readinessProbe: {httpGet: {path: /readyz, port: 8000}, periodSeconds: 10}
          livenessProbe: {httpGet: {path: /healthz, port: 8000}, periodSeconds: 20}
          resources: {requests: {cpu: 500m, memory: 1Gi}, limits: {memory: 4Gi}}
---
apiVersion: v1
kind: Service
metadata: {name: hoi-gateway, labels: {app: hoi}}
spec:
  selector: {app: hoi, component: gateway}
  ports: [{name: http, port: 80, targetPort: 8000}]
