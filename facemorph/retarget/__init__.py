"""Retargeting: conversion maps (the paper's matrix), least-squares matching, dense deformation transfer."""
