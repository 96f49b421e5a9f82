"""Scripted demonstration solvers for tasks ManiSkill ships no motion-planning solution for."""
