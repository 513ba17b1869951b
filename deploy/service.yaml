# gRPC is HTTP/2: one client connection stays on one pod behind a plain ClusterIP Service. Clients
# should balance per call (gRPC's round_robin over the headless Service below, or a mesh/ingress
# that balances HTTP/2 streams, like nginx's grpc_pass in docker/compose.yaml).
apiVersion: v1
kind: Service
metadata:
  name: skupatch
  labels: {app.kubernetes.io/name: skupatch}
spec:
  selector: {app.kubernetes.io/name: skupatch}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c}
---
# Headless: DNS returns every ready pod, for client-side round_robin (dns:///skupatch-pods:50051).
apiVersion: v1
kind: Service
metadata:
  name: skupatch-pods
  labels: {app.kubernetes.io/name: skupatch}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: skupatch}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
    - {name: metrics, port: 9090, targetPort: metrics}
