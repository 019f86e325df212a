audit_recorder:
  ros__parameters:
    nice: 10
