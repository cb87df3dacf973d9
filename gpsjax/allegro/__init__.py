"""The Allegro hand on the MJX wing: hand (joint and actuator order, torque limits,
armature, scenes, the servo that holds unused joints, the hand's state, observation and
reset) and tactile (the fingertip taxels, the hand's sensing hook).
"""
