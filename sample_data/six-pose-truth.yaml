format: imutool-calibration
version: 1
created: '2026-12-16T15:30:12Z'
sensor:
  name: simulated six-pose, seed 1
# accelerometer: corrected = matrix @ (raw - offset)      [m/s^2]
accelerometer:
  offset: [0.15, -0.1, 0.25]
  matrix:
  - [0.9900990099009901, 0.0, 0.0]
  - [-0.008640463159167116, 1.0152670846555705, 0.0]
  - [0.008716199250243951, -0.008860439024161035, 0.9804668246291132]
  method: truth
  quality: {source: 'imutool simulate: the true parameters'}
# gyroscope: corrected = matrix @ (raw - offset)      [rad/s] (no matrix: identity)
gyroscope:
  offset: [0.007974329818590555, -0.004967355934882644, 0.011962401148401877]
  quality: {source: 'imutool simulate: the true parameters', offset: mean of the true bias}
# magnetometer: corrected = soft_iron @ (raw - hard_iron) [uT]
magnetometer:
  hard_iron: [12.0, -25.0, 8.0]
  soft_iron:
  - [0.9536298578476298, -0.03032193904412768, 0.020084628434373964]
  - [-0.03032193904412768, 1.0335783787999921, -0.04153423161671509]
  - [0.020084628434373964, -0.04153423161671509, 0.9921416453795605]
  field_strength: 50.0
  quality: {source: 'imutool simulate: the true parameters'}
