# The database URL and the clients' bearer token. Replace both values (or create the Secret with
#   kubectl create secret generic skupatch --from-literal=database-url=postgres://... \
#     --from-file=auth-token=./token)
apiVersion: v1
kind: Secret
metadata:
  name: skupatch
  labels: {app.kubernetes.io/name: skupatch}
type: Opaque
stringData:
  database-url: postgres://skupatch:change-me@postgres.skupatch.svc:5432/skupatch?sslmode=prefer
  auth-token: change-me-token
