# kubectl apply -k deploy/k8s   (after make-secret.sh has created the Secret pbrl-keys)
#
# Set the image you pushed (deploy/docker/Dockerfile) here, or with
#   kustomize edit set image pbrl=REGISTRY/pbrl:TAG
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - coordinator.yaml
  - worker.yaml
images:
  - name: pbrl
    newName: pbrl
    newTag: latest
