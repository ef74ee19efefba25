# @package logger.csv
{}
