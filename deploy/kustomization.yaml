# kubectl apply -k deploy/   (PostgreSQL itself is not part of this: use a managed one or an operator)
resources:
  - secret.yaml
  - deployment.yaml
  - service.yaml
  - pdb.yaml
  - hpa.yaml
