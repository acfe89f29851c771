# A batch of transforms, as on /tf and /tf_static.
geometry_msgs/TransformStamped[] transforms
