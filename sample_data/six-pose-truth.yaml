format: imutool-calibration
version: 1
created: '2026-12-14T20:56:00Z'
sensor:
  name: simulated six-pose, seed 1
# accelerometer: corrected = matrix @ (raw - offset)      [m/s^2]
accelerometer:
  offset: [0.15, -0.1, 0.25]
  matrix:
  - [0.9901748832599756, -0.006225471784475373, 0.006117729895454262]
  - [-0.006225471784475374, 1.0153062254746956, -0.0061948796003976955]
  - [0.0061177298954542625, -0.0061948796003976955, 0.9804672863652698]
  method: truth
  quality: {source: 'imutool simulate: the true parameters'}
# gyroscope: corrected = raw - offset                  [rad/s]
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
