apiVersion: apps/v1
kind: Deployment
metadata:
  name: skupatch
  labels: {app.kubernetes.io/name: skupatch}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: skupatch}
  strategy:
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  template:
    metadata:
      labels: {app.kubernetes.io/name: skupatch}
    spec:
      terminationGracePeriodSeconds: 30
      # Spread replicas over nodes: one node lost takes one replica, not the fleet.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app.kubernetes.io/name: skupatch}
      securityContext:
        runAsNonRoot: true
        runAsUser: 65534
        runAsGroup: 65534
      containers:
        - name: skupatch
          image: skupatch:latest   # built by docker/build_image.sh; push it to your registry
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9090}
          env:
            - name: SKUPATCH_DATABASE
              valueFrom:
                secretKeyRef: {name: skupatch, key: database-url}
            - name: SKUPATCH_AUTH_TOKEN_FILE
              value: /run/secrets/skupatch/auth-token
            # Pool per replica; replicas x (this + 1) must stay under PostgreSQL's max_connections.
            - {name: SKUPATCH_DATABASE_MAX_CONNECTIONS, value: "4"}
            - {name: SKUPATCH_MAX_BATCH_SIZE, value: "8"}
            - {name: SKUPATCH_MAX_QUEUE, value: "128"}
            # Model compute threads = the CPU the pod is given.
            - {name: SKUPATCH_THREADS, value: "2"}
          volumeMounts:
            - {name: secrets, mountPath: /run/secrets/skupatch, readOnly: true}
          resources:
            requests: {cpu: "2", memory: 768Mi}
            limits: {cpu: "2", memory: 1536Mi}
          # grpc.health.v1 (no auth on it): SERVING once the model is loaded and warmed up and
          # while the database answers. Readiness takes a replica out of the Service while its
          # database link is down; it comes back by itself.
          readinessProbe:
            grpc: {port: 50051}
            periodSeconds: 2
            failureThreshold: 2
          # Liveness asks the `liveness` health entry, SERVING whenever the process answers: a
          # database outage makes replicas unready, it must not restart them all.
          livenessProbe:
            grpc: {port: 50051, service: liveness}
            initialDelaySeconds: 5
            periodSeconds: 10
            failureThreshold: 3
      volumes:
        - name: secrets
          secret:
            secretName: skupatch
            items: [{key: auth-token, path: auth-token}]
