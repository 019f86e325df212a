# A few hundred samples of the whole graph: plant, controller, filter, adaptor, recorder.
scenario:
  ros__parameters:
    samples: 250
    events:
      - {parameter: disturbance_scale, value: 0.7, at_sample: 200}
