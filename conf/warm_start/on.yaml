# @package planner
warm_start: true
