//! PointMaze (D4RL maze2d): simulator, demonstrations, RTD/RAIL safety filter as a JM2D potential
