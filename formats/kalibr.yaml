# Kalibr IMU noise parameters (imu.yaml), written by calc export
# {source}
#Accelerometers
accelerometer_noise_density: {accelerometer.white in m/s^2/sqrt(Hz)}   #Noise density (continuous-time)
accelerometer_random_walk: {accelerometer.walk in m/s^3/sqrt(Hz)}   #Bias random walk

#Gyroscopes
gyroscope_noise_density: {gyroscope.white in rad/s/sqrt(Hz)}   #Noise density (continuous-time)
gyroscope_random_walk: {gyroscope.walk in rad/s^2/sqrt(Hz)}   #Bias random walk

rostopic: {rostopic=/imu0}   #the IMU ROS topic
update_rate: {rate in Hz}   #Hz (for discretization of the values above)
