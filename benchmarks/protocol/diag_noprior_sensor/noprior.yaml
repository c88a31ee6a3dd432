frontend:
  motion_prior: false
