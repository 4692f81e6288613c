"""Where training and evaluation samples come from: the generator's stream and render server
(or any local iterator), posed image folders, and a 6-DoF run's image index. Stands on the
trainer's ground (config, errors, settings) only."""
