# @package planner
horizon: short
